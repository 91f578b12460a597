"""Fixtures: a loopback UR controller process per test, each on its own 127.0.0.x address."""

from __future__ import annotations

import itertools
import json
import os
import select
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest

PLUGIN_ROOT = Path(__file__).resolve().parents[2]
if str(PLUGIN_ROOT) not in sys.path:  # the plugin may not be installed (pip install -e plugins/ravla-ur5e)
    sys.path.insert(0, str(PLUGIN_ROOT))

# the real ur_rtde client is what these tests exercise: a missing ur-rtde (pip install -e
# "plugins/ravla-ur5e[rtde]", as scripts/setup.sh does) is an error, not a skip
import rtde_control  # noqa: E402,F401

# a different block of addresses per test process, so two runs at once do not collide
_hosts = itertools.count(20 + (os.getpid() % 23) * 10)


def next_host() -> str:
    return f"127.0.0.{2 + next(_hosts) % 250}"


class Controller:
    def __init__(self, proc: subprocess.Popen, host: str, events: Path):
        self.proc, self.host, self.events_path = proc, host, events

    def events(self) -> list[dict]:
        if not self.events_path.exists():
            return []
        return [json.loads(line) for line in self.events_path.read_text().splitlines() if line.strip()]

    def names(self) -> list[str]:
        return [e["event"] for e in self.events()]

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=5)


@contextmanager
def loopback(tmp_path: Path, *extra: str):
    host = next_host()
    events = tmp_path / f"events-{host}.jsonl"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(PLUGIN_ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ravla_ur5e.rtde.loopback",
            "--host",
            host,
            "--events",
            str(events),
            "--tick-hz",
            "125",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 20.0)
        line = proc.stdout.readline() if ready else ""
        if "ready" not in line:
            proc.kill()
            raise RuntimeError(f"loopback did not start on {host}: {line!r} {proc.stderr.read()[-2000:]}")
        yield Controller(proc, host, events)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=5)


@pytest.fixture
def controller(tmp_path):
    with loopback(tmp_path) as c:
        yield c


@pytest.fixture
def make_controller(tmp_path):
    """For tests that need options (e.g. --silent)."""
    stack = []

    def make(*extra: str) -> Controller:
        cm = loopback(tmp_path, *extra)
        stack.append(cm)
        return cm.__enter__()

    yield make
    for cm in reversed(stack):
        cm.__exit__(None, None, None)
