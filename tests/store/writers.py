"""Writer processes for the store's crash tests: start ``procs.py``, read its progress lines
(``begin i`` / ``committed i``), and SIGKILL it part-way through an append it has just timed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

PROCS = str(Path(__file__).with_name("procs.py"))


def spawn(*args: object, lease: float | None = None) -> subprocess.Popen:
    env = {**os.environ, **({"RAVLA_TEST_LEASE_SECONDS": str(lease)} if lease is not None else {})}
    return subprocess.Popen(
        [sys.executable, PROCS, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )


def wait_line(proc: subprocess.Popen, prefix: str, timeout: float = 120) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.startswith(prefix):
            return line.strip()
        if not line and proc.poll() is not None:
            raise AssertionError(f"process ended before '{prefix}': {proc.stderr.read()}")
    raise AssertionError(f"no '{prefix}' within {timeout}s")


def kill_mid_append(proc: subprocess.Popen, start: int, fraction: float, timeout: float = 120) -> float:
    """Time the writer's append of episode ``start + 1``, then SIGKILL it ``fraction`` of that
    time into its next append (fixed delays miss appends that run slower or faster than assumed:
    a CI run's S3 appends took ~1 s, longer than every delay tried). Returns the measured seconds."""
    wait_line(proc, f"begin {start + 1}", timeout)
    t0 = time.monotonic()
    wait_line(proc, f"committed {start + 1}", timeout)
    append_s = time.monotonic() - t0
    wait_line(proc, f"begin {start + 2}", timeout)
    time.sleep(fraction * append_s)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    return append_s
