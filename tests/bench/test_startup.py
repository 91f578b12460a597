"""``ravla bench cli`` times ravla's start-up in fresh processes, this checkout beside a baseline (a
revision checked out as a temporary git worktree, or a checkout directory) in one run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ravla.bench.startup import heavy_imports

REPO = Path(__file__).parents[2]


def test_heavy_imports_are_read_from_importtime_lines():
    text = "\n".join(
        [
            "import time: self [us] | cumulative | imported package",
            "import time:       120 |        120 |   torchvision_like",
            "import time:      5000 |    2700000 | torch",
            "import time:        40 |         40 |     zarr.core.array",
            "import time:        40 |         40 |     numpy",
            "WARNING something: not an import line | with | bars",
        ]
    )
    assert heavy_imports(text) == ["torch", "zarr"]
    assert heavy_imports("import time:   1 |   1 | typer\n") == []


def ravla(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ravla", *args], capture_output=True, text=True, timeout=timeout, cwd=REPO
    )


@pytest.mark.slow
def test_a_revision_is_timed_beside_this_checkout_and_its_worktree_removed(tmp_path):
    out = tmp_path / "cli.json"
    before = subprocess.run(["git", "-C", str(REPO), "worktree", "list"], capture_output=True, text=True).stdout
    r = ravla("bench", "cli", "--runs", "1", "--warmup", "0", "--baseline", "HEAD", "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert [s["label"] for s in res["sides"]] == ["baseline HEAD", "this checkout"]
    assert res["sides"][0]["pythonpath"][0].endswith("checkout")  # the worktree first on its PYTHONPATH
    rows = {(row["side"], row["command"]): row for row in res["rows"]}
    assert set(rows) == {
        (side, cmd) for side in ("baseline HEAD", "this checkout") for cmd in ("ravla --version", "ravla --help")
    }
    assert all(row["exit"] == 0 and row["median_s"] > 0 and row["runs"] == 1 for row in rows.values())
    assert rows[("this checkout", "ravla --version")]["imports"] == []
    assert "ravla --help: baseline HEAD " in r.stdout and " s → " in r.stdout, r.stdout
    after = subprocess.run(["git", "-C", str(REPO), "worktree", "list"], capture_output=True, text=True).stdout
    assert after == before and not Path(res["sides"][0]["pythonpath"][0]).exists()


def test_a_baseline_that_is_neither_a_revision_nor_a_checkout_is_one_line(tmp_path):
    r = ravla("bench", "cli", "--runs", "1", "--baseline", "no-such-revision-xyz", timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "cannot check out 'no-such-revision-xyz'" in r.stderr and "--baseline" in r.stderr
    r = ravla("bench", "cli", "--runs", "1", "--baseline", str(tmp_path), timeout=120)
    assert r.returncode == 2 and "not a ravla checkout" in r.stderr and r.stderr.count("\n") == 1, r.stderr
