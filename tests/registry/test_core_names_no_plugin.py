"""The core package names no plugin: plugins reach it only through entry points.

Checked on the syntax tree of every module under ravla/ (comments are not in it; docstrings are
left out): no import of a plugin's package and no string naming a plugin's kind or distribution.
Then what the core does instead: the default embodiment is the only installed one, robots come from
the embodiment plugin, plugin commands from the ``ravla.cli`` entry-point group, the report's
versions from the registry."""

import ast
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest

from ravla.errors import RavlaError
from ravla.registry import GROUPS, registry

CORE = Path(__file__).parents[2] / "ravla"


def _plugin_names() -> set[str]:
    """Kinds, distributions and packages of every installed plugin that is not ravla's own."""
    names: set[str] = set()
    for group in GROUPS.values():
        for ep in entry_points(group=group):
            if ep.dist is not None and ep.dist.name != "ravla":
                names |= {ep.name, ep.dist.name, ep.value.split(".")[0].split(":")[0]}
    return names


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(body, list)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            out.add(id(body[0].value))
    return out


def _mentions(path: Path, names: set[str], root: Path = CORE.parent) -> list[str]:
    tree = ast.parse(path.read_text())
    skip = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name.split(".")[0] in names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in names:
            found.append(node.module)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip:
            # a kind named as a whole string ("ur5e"); a package or distribution anywhere in one
            found += [n for n in names if node.value == n or (n.startswith("ravla") and n in node.value)]
    return [f"{path.relative_to(root)}:{f}" for f in found]


def test_plugins_are_installed_so_the_check_has_something_to_find():
    names = _plugin_names()
    assert {"ur5e", "ravla_ur5e", "libero", "ravla_libero"} <= names


def test_no_core_module_imports_or_names_a_plugin():
    names = _plugin_names()
    hits = [h for p in sorted(CORE.rglob("*.py")) for h in _mentions(p, names)]
    assert hits == []


def test_the_check_finds_a_plugin_name_where_there_is_one(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text(
        '"""ur5e in a docstring is fine."""\nimport ravla_libero.bench\nKIND = "ur5e"\n'
        'ROBOT = "ur5e-rtde"  # a comment naming ravla_libero is fine too\nOK = "ur5eish"\n'
    )
    found = _mentions(bad, {"ur5e", "ravla_libero"}, root=tmp_path)
    assert sorted(found) == ["bad.py:ravla_libero.bench", "bad.py:ur5e"]


def test_the_default_embodiment_is_the_only_installed_one(monkeypatch, tmp_path):
    from ravla.spec import load_spec, section_default

    spec = tmp_path / "s.yaml"
    spec.write_text("name: x\ntasks: {train: [open-drawer]}\n")
    reg = registry()
    kinds = reg.kinds("embodiments")
    assert len(kinds) > 1  # ur5e and libero here: a spec must name one
    assert section_default("embodiment") == {}
    with pytest.raises(RavlaError, match=r"embodiment.*missing 'kind'; installed: libero, ur5e"):
        load_spec(spec)
    monkeypatch.setattr(type(reg), "kinds", lambda self, group: ["ur5e"] if group == "embodiments" else kinds)
    assert section_default("embodiment") == {"kind": "ur5e"}


def test_an_unknown_robot_is_one_line_naming_the_embodiments_robots(tmp_path):
    spec = Path(__file__).parents[2] / "configs" / "quickstart.yaml"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ravla.cli",
            "run",
            str(spec),
            "--robot",
            "franka",
            "--method",
            "ra-vla",
            "-o",
            f"store.root={tmp_path}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    said = " ".join(r.stderr.split())
    assert "unknown robot 'franka' for embodiment 'ur5e'; robots: sim, ur5e-rtde" in said and "--robot" in said
    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "run", str(spec), "--method", "ra-vla", "-o", f"store.root={tmp_path}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "--robot ur5e-rtde needs --host" in " ".join(r.stderr.split())


def test_the_robot_options_are_the_plugins_and_re_validated():
    from ravla_ur5e.embodiment import UR5e

    opts = UR5e.robot_options(UR5e.Options(image_size=64), "ur5e-rtde", "10.0.0.2")
    assert opts.backend == "rtde" and opts.rtde["host"] == "10.0.0.2" and opts.image_size == 64
    assert isinstance(opts, UR5e.Options)


def test_plugin_commands_come_from_the_cli_entry_point_group():
    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "bench", "--help"], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and "libero" in r.stdout
    (ep,) = [e for e in entry_points(group="ravla.cli") if e.dist and e.dist.name == "ravla-libero"]
    assert ep.name == "bench" and ep.value == "ravla_libero.bench:register"


def test_the_report_lists_the_installed_plugin_distributions():
    from ravla.evaluate.report import versions

    v = versions()
    for dist in registry().distributions():
        assert dist in v, dist
    assert {"ravla-ur5e", "ravla-libero"} <= set(registry().distributions())
