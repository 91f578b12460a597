"""A spec nested thousands of levels deep is one line (exit 2), refused before anything recurses."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ravla.errors import RavlaError
from ravla.spec import load_spec, spec_from_dict

N = 5000  # deep enough to exhaust Python's default recursion limit in yaml, deepcopy and pydantic
DEEP = {
    "flow": "name: deep\nsource: " + "[" * N + "]" * N + "\n",
    "block": "name: deep\nsource:\n" + "".join("  " * (i + 1) + "a:\n" for i in range(N)) + "  " * (N + 1) + "1\n",
}


@pytest.mark.parametrize("style", DEEP)
def test_a_spec_nested_5000_levels_is_one_line_exit_2(tmp_path, style):
    p = tmp_path / "deep.yaml"
    p.write_text(DEEP[style])
    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "validate", str(p)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
    assert "deep.yaml:" in r.stderr and "nested more than 64 levels deep" in r.stderr


def test_a_deep_override_value_and_a_deep_dict_are_refused_too(tmp_path):
    p = tmp_path / "ok.yaml"
    p.write_text("name: ok\n")
    with pytest.raises(RavlaError, match="-o source.x:1:.*nested more than"):
        load_spec(p, ["source.x=" + "[" * N + "]" * N])
    deep: dict = {}
    inner = deep
    for _ in range(N):
        inner["a"] = {}
        inner = inner["a"]
    with pytest.raises(RavlaError, match=r"api: source: nested more than"):
        spec_from_dict({"name": "x", "source": deep}, source="api")


def test_an_ordinary_spec_is_far_from_the_depth_limit(tmp_path):
    p = tmp_path / "ok.yaml"
    p.write_text(
        "name: ok\nembodiment: {kind: ur5e}\ntasks: {train: [stack-box], held_out: [close-drawer]}\n"
        "methods:\n  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1}}\n"
    )
    assert load_spec(p).methods[0].name == "ra-vla"
