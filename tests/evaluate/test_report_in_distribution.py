"""The report keeps in-distribution tasks apart from the held-out ones it averages."""

from ravla.evaluate.report import _task_sets, main_table


def _rate(r):
    return {"success": {"rate": r}, "subgoal": {"rate": r}}


def _evaluation():
    rates = {"tasks": {"held": _rate(0.1), "trained": _rate(0.9)}, "groups": {}, "average": _rate(0.1)["success"]}
    return {
        "held_out": ["held", "trained"],
        "in_distribution": ["trained"],
        "subgoals": {},
        "methods": {"vanilla": {"kind": "method", "rates": {**rates, "average": {"success": {"rate": 0.1}}}}},
    }


def test_the_main_table_labels_in_distribution_columns_and_the_held_out_average():
    header = main_table(_evaluation()).splitlines()[0]
    assert "| held: success |" in header and "| trained (in distribution): success |" in header
    assert header.endswith("| Average (held-out) |")


def test_the_task_line_names_both_sets():
    assert _task_sets(_evaluation()).startswith("Held-out tasks: held. In distribution")
    assert "trained" in _task_sets(_evaluation()).split("In distribution")[1]
    assert main_table({**_evaluation(), "in_distribution": []}).splitlines()[0].endswith("| Average |")
