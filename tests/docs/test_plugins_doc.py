"""docs/plugins.md runs: its titled code blocks are a plugin package, written out as they stand,
installed with pip into a directory of its own, listed by ``ravla plugins``, and its own tests —
the conformance kit and a tiny compose with its kinds — pass."""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

DOC = Path(__file__).parents[2] / "docs" / "plugins.md"
BLOCK = re.compile(r'^```(\w+) title="([^"]+)"\n(.*?)^```$', re.MULTILINE | re.DOTALL)


def blocks() -> dict[str, str]:
    """path → text of every code block of the doc annotated with a title."""
    found = BLOCK.findall(DOC.read_text())
    out = {path: text for _, path, text in found}
    assert len(out) == len(found), "two blocks of docs/plugins.md have the same title"
    return out


def write_package(root: Path) -> Path:
    for path, text in blocks().items():
        dest = root / path
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(text)
    return root


def test_the_example_package_is_complete():
    files = blocks()
    assert {
        "pyproject.toml",
        "ravla_contrib_demo/retriever.py",
        "ravla_contrib_demo/grounding.py",
        "tests/test_demo.py",
    } <= set(files)
    eps = tomllib.loads(files["pyproject.toml"])["project"]["entry-points"]
    assert set(eps) == {"ravla.retrievers", "ravla.grounding", "ravla.heads"}
    for group in eps.values():
        for target in group.values():
            module, _, attr = target.partition(":")
            source = files[module.replace(".", "/") + ".py"]
            assert re.search(rf"^class {attr}\b", source, re.MULTILINE), f"{target} is not in the doc"


def test_the_example_kinds_pass_the_kit_in_process(tmp_path):
    """The quick half (no compose): the doc's classes, imported from where the doc's blocks were written."""
    from ravla.testing import check_grounding, check_head, check_retriever

    write_package(tmp_path)
    sys.path.insert(0, str(tmp_path))
    try:
        retriever = importlib.import_module("ravla_contrib_demo.retriever")
        grounding = importlib.import_module("ravla_contrib_demo.grounding")
        head = importlib.import_module("ravla_contrib_demo.head")
        check_retriever(retriever.RandomProjection, {"dim": 16}, compose=False)
        check_grounding(grounding.FixedBlend, {"k": 2}, compose=False)
        check_head(head.MeanStateHead, {"hidden": 8}, compose=False)
    finally:
        sys.path.remove(str(tmp_path))
        for name in [m for m in sys.modules if m.split(".")[0] == "ravla_contrib_demo"]:
            del sys.modules[name]


@pytest.mark.slow  # a pip install and three compose runs in subprocesses: 15 s alone, 50 s on a busy machine
def test_the_doc_package_installs_conforms_and_composes(tmp_path):
    src = write_package(tmp_path / "src")
    site = tmp_path / "site"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--target",
            str(site),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert (site / "ravla_contrib_demo" / "grounding.py").is_file()
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p),
        "OMP_NUM_THREADS": "1",
        # wide enough that each kind is one row of the table (a longer kind name elsewhere narrows
        # the options column, and rich wraps it)
        "COLUMNS": "250",
    }
    # run from a directory that is neither the sources nor the checkout: the package comes from the install
    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "plugins"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    rows = {
        name: next((line for line in r.stdout.splitlines() if f" {name} " in line), "")
        for name in ("random-proj", "fixed-blend", "mean-state")
    }
    assert "ravla-contrib-demo" in rows["random-proj"] and "dim=64" in rows["random-proj"], r.stdout
    assert "ravla-contrib-demo" in rows["fixed-blend"] and "weight=0.3" in rows["fixed-blend"], r.stdout
    assert "ravla-contrib-demo" in rows["mean-state"] and "hidden=32" in rows["mean-state"], r.stdout
    assert "ravla-contrib-demo" not in r.stderr, r.stderr  # nothing of it failed to load
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(src / "tests")],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "4 passed" in r.stdout, r.stdout[-2000:]  # three kinds conform, all three in one compose
    assert (
        str(site)
        in subprocess.run(
            [sys.executable, "-c", "import ravla_contrib_demo; print(ravla_contrib_demo.__file__)"],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
        ).stdout
    )
