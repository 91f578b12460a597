"""``ravla bench cli``: how long the command line takes to start, in fresh processes.

Each command (default ``ravla --version`` and ``ravla --help``) runs ``--runs`` times in a new
interpreter, as the ``ravla`` console script runs it (``from ravla.cli import main; main()``), after
``--warmup`` untimed runs (the first start reads the files from disk; the later ones from the page
cache, as a user's second command does). The wall time of the whole process is taken, from spawn to
exit; medians with p10 / p90. One more run per command under ``python -X importtime`` says which
heavy packages (torch, zarr) the command imported.

With a baseline (``--baseline REV`` or a checkout directory, and/or ``--baseline-python``), the same
commands also run on that side, every (side, command) pair once per round in a random order, so
that load on the machine hits both sides alike: before and after in one run. A revision is checked
out with ``git worktree add`` into a temporary directory (removed afterwards) and run by the same
interpreter with that checkout first on ``PYTHONPATH`` (its ``packages/*`` and ``plugins/*``
too), so only the code differs.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ravla.errors import RavlaError

HEAVY = ("torch", "zarr")  # what a light command must not import
# what the ``ravla`` console script runs; without ``-c``'s current directory first on sys.path (the
# script has none), which would import a ravla found there over the side's own
ENTRY = "import sys; del sys.path[0]; from ravla.cli import main; sys.argv[0] = 'ravla'; sys.exit(main())"


@dataclass
class Side:
    """One way of running ravla: an interpreter and what goes first on its ``PYTHONPATH``."""

    label: str
    python: str
    path: list[str] | None = None  # None: this environment's PYTHONPATH, as it is

    def env(self) -> dict[str, str]:
        env = dict(os.environ, COLUMNS="100", NO_COLOR="1")  # the help at one width on both sides
        if self.path is not None:
            env["PYTHONPATH"] = os.pathsep.join(self.path)
        return env


def checkout_path(root: Path) -> list[str]:
    """A checkout's import roots: the repository (``ravla``) and each ``packages/*`` and ``plugins/*``."""
    if not (root / "ravla" / "cli.py").is_file():
        raise RavlaError(f"{root} is not a ravla checkout (no ravla/cli.py)", where="--baseline")
    extra = sorted(p for d in ("packages", "plugins") for p in (root / d).glob("*") if p.is_dir())
    return [str(root), *map(str, extra)]


def repository() -> Path:
    """The git checkout this ravla runs from."""
    import ravla

    root = Path(ravla.__file__).resolve().parents[1]
    if not (root / ".git").exists():
        raise RavlaError(f"ravla runs from {root}, not a git checkout: give --baseline a directory", where="--baseline")
    return root


@contextmanager
def worktree(rev: str) -> Iterator[Path]:
    """``rev`` of this ravla's repository checked out in a temporary directory (removed afterwards)."""
    repo = repository()
    tmp = Path(tempfile.mkdtemp(prefix="ravla-bench-cli-"))
    dest = tmp / "checkout"
    r = subprocess.run(
        ["git", "-C", str(repo), "worktree", "add", "--detach", str(dest), rev], capture_output=True, text=True
    )
    if r.returncode:
        shutil.rmtree(tmp, ignore_errors=True)
        last = (r.stderr.strip().splitlines() or ["git failed"])[-1]
        raise RavlaError(f"cannot check out '{rev}': {last}", where="--baseline")
    try:
        yield dest
    finally:
        subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(dest)], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)


def run_once(side: Side, args: list[str], *, importtime: bool = False) -> tuple[float, int, str]:
    """(seconds, exit status, stderr) of one fresh ``ravla ARGS`` on ``side``."""
    cmd = [side.python, *(["-X", "importtime"] if importtime else []), "-c", ENTRY, *args]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=side.env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return time.perf_counter() - t0, r.returncode, r.stderr


def heavy_imports(importtime_stderr: str) -> list[str]:
    """The packages of ``HEAVY`` a ``python -X importtime`` run imported, from its stderr."""
    seen = set()
    for line in importtime_stderr.splitlines():
        if line.startswith("import time:") and line.count("|") == 2:
            name = line.rsplit("|", 1)[1].strip().split(".")[0]
            if name in HEAVY:
                seen.add(name)
    return sorted(seen)


def _quantile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    pos = q * (len(s) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def measure(sides: list[Side], commands: list[list[str]], *, runs: int, warmup: int, seed: int = 0) -> dict[str, Any]:
    """Per (side, command): median / p10 / p90 / min seconds over ``runs``, exit status, heavy imports."""
    import random

    if runs < 1:
        raise RavlaError("--runs must be at least 1", where="--runs")
    rng = random.Random(seed)
    pairs = [(s, c) for s in sides for c in commands]
    times: dict[tuple[int, int], list[float]] = {(i, j): [] for i in range(len(sides)) for j in range(len(commands))}
    status: dict[tuple[int, int], int] = {}
    for r in range(warmup + runs):
        order = list(range(len(pairs)))
        rng.shuffle(order)
        for p in order:
            side, cmd = pairs[p]
            key = (sides.index(side), commands.index(cmd))
            took, rc, _ = run_once(side, cmd)
            status[key] = max(status.get(key, 0), rc)
            if r >= warmup:
                times[key].append(took)
    rows: list[dict[str, Any]] = []
    for (i, j), t in times.items():
        _, _, stderr = run_once(sides[i], commands[j], importtime=True)
        rows.append(
            {
                "side": sides[i].label,
                "command": "ravla " + " ".join(commands[j]),
                "median_s": _quantile(t, 0.5),
                "p10_s": _quantile(t, 0.1),
                "p90_s": _quantile(t, 0.9),
                "min_s": min(t),
                "runs": len(t),
                "exit": status[(i, j)],
                "imports": heavy_imports(stderr),
            }
        )
    base = sides[0].label
    for row in rows:
        ref = next(r for r in rows if r["side"] == base and r["command"] == row["command"])
        row["vs_first"] = row["median_s"] / ref["median_s"]
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "rows": rows,
        "sides": [{"label": s.label, "python": s.python, "pythonpath": s.path} for s in sides],
        "setup": {
            "runs": runs,
            "warmup": warmup,
            "python": platform.python_version(),
            "machine": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "load_average_end": list(load) if load else None,
        },
    }


def this_side(label: str = "this checkout") -> Side:
    return Side(label, sys.executable)
