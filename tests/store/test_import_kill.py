"""A SIGKILLed `ravla buffer import` into a new store is all-or-nothing from the first episode: the
store's manifest holds its episode index (count 0) before any row is written, so a reader counts by
it and never by a half-grown meta/episode_ends. Real processes, killed with SIGKILL part-way through
the writes of an import whose length was measured first."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ravla.data.lerobot import write_lerobot

N = 10  # episodes: enough that the writes of one import take a measurable while


def ravla(*args: str) -> list[str]:
    return [sys.executable, "-m", "ravla.cli", *args]


def info(store: Path) -> tuple[int, str]:
    """(episodes, what `buffer info` said): -1 where it refused the store (no manifest: nothing there)."""
    r = subprocess.run(ravla("buffer", "info", str(store)), capture_output=True, text=True, timeout=120)
    said = " ".join((r.stdout + r.stderr).split())
    if r.returncode == 2 and "no ravla store here" in said:
        return -1, said
    assert r.returncode == 0 and "Traceback" not in said, said
    m = re.search(r": (\d+) episodes, (\d+) frames", said)
    assert m, said
    return int(m.group(1)), said


def writing_started(store: Path) -> bool:
    return (store / "episodes.zarr/zarr.json").is_file()


def run_import(dataset: Path, store: Path, kill_after: float | None = None) -> tuple[subprocess.Popen, float, float]:
    """Start the import; with ``kill_after``, SIGKILL it that many seconds after its first write.
    Returns the process, the seconds until its first write and until it ended."""
    t0 = time.monotonic()
    proc = subprocess.Popen(
        ravla("buffer", "import", str(dataset), "--store", str(store), "--format", "lerobot"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    while not writing_started(store) and proc.poll() is None:
        time.sleep(0.002)
    first = time.monotonic() - t0
    if kill_after is not None:
        time.sleep(kill_after)
        os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=300)
    return proc, first, time.monotonic() - t0


@pytest.mark.slow
def test_a_killed_import_into_a_new_store_shows_nothing_or_everything(tmp_path, episode_factory):
    ds = tmp_path / "ds"
    write_lerobot([episode_factory(T=30, seed=i, image=32) for i in range(N)], ds, fps=10)
    proc, first, total = run_import(ds, tmp_path / "measured")
    assert proc.returncode == 0, proc.stderr
    assert info(tmp_path / "measured")[0] == N
    writes = total - first  # the episodes' rows, metadata and ends, then the commit
    assert writes > 0.05, f"the import's writes took {writes:.3f} s: too short to kill part-way"
    killed_mid_write = 0
    for k, fraction in enumerate((0.2, 0.5, 0.8)):
        store = tmp_path / f"new-{k}"
        proc, _, _ = run_import(ds, store, kill_after=fraction * writes)
        killed_mid_write += proc.returncode == -signal.SIGKILL and writing_started(store)
        n, said = info(store)
        assert n in (-1, 0, N), f"killed {fraction:.0%} into its writes, the new store shows {n} episodes: {said}"
    assert killed_mid_write >= 2, "the kills missed the import's writes (it ran faster than measured)"
    # the import run again completes the last one, once
    again = subprocess.run(
        ravla("buffer", "import", str(ds), "--store", str(store), "--format", "lerobot"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert again.returncode == 0 and info(store)[0] == N, again.stderr
