"""The suite-wide guard (every test under tests/ and plugins/): scheduling is left as it was."""

from __future__ import annotations

import os

import pytest


def _scheduling() -> tuple[int, int, int]:
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.getpriority(os.PRIO_PROCESS, 0)


@pytest.fixture(autouse=True)
def _scheduling_unchanged():
    """Fail the test after which this process's scheduling changed, and put it back.

    A library that makes the test process real-time (SVT-AV1 does, as root) hands every later thread
    and process SCHED_FIFO: one busy loop then owns a core and the suite hangs, watchdogs included.
    """
    before = _scheduling()
    yield
    after = _scheduling()
    if after != before:
        os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
        try:
            os.setpriority(os.PRIO_PROCESS, 0, before[2])
        except PermissionError:  # a nice raised by the test cannot be lowered back without root
            pass
        pytest.fail(
            f"this test changed the process's scheduling (policy, rt priority, nice) {before} -> {after}; restored",
            pytrace=False,
        )
