"""When a stage runs again because its spec changed, the log names the fields that changed and
their old and new values, not only the section."""

from __future__ import annotations

from ravla.runner import _changed_fields


def test_nested_fields_and_list_items_are_named_with_their_values():
    old = {"kind": "tiny", "width": 64, "m": [{"name": "a", "w": 0.1}, {"name": "b", "w": 0.1}]}
    new = {"kind": "tiny", "width": 96, "m": [{"name": "a", "w": 0.1}, {"name": "b", "w": 0.5}]}
    assert _changed_fields(old, new, "backbone") == ["backbone.m[1].w 0.1 → 0.5", "backbone.width 64 → 96"]


def test_a_list_of_another_length_and_an_added_key_are_named_whole():
    assert _changed_fields({"ks": [1, 2]}, {"ks": [1, 2, 4], "new": True}, "evaluate") == [
        "evaluate.ks [1, 2] → [1, 2, 4]",
        "evaluate.new null → true",
    ]
    assert _changed_fields({"a": 1}, {"a": 1}, "x") == []


def test_a_long_value_is_cut_short():
    (line,) = _changed_fields({"t": ["x" * 50]}, {"t": []}, "tasks")
    assert line.startswith('tasks.t ["xxx') and "…" in line and line.endswith("→ []")
    assert len(line.split(" → ")[0]) <= len("tasks.t ") + 40
