"""Fixtures: the numpy NearestPolicy and a policy server around it on a free loopback port; the real
policy trained a few steps on the toy world."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from nearest_policy import NearestPolicy  # noqa: E402

from ravla.serve.server import PolicyServer  # noqa: E402


@pytest.fixture
def policy():
    return NearestPolicy()


@pytest.fixture
def server(policy):
    with PolicyServer(policy, host="127.0.0.1", port=0) as s:
        yield s


@pytest.fixture
def loopback_controller(tmp_path):
    """A loopback UR controller process on its own 127.0.0.x address (needs ravla-ur5e and ur-rtde)."""
    import os
    import select
    import subprocess

    import rtde_control  # noqa: F401  (the real client; part of the test install, never skipped)

    import ravla_ur5e.rtde.loopback  # noqa: F401

    host = f"127.0.0.{200 + os.getpid() % 50}"
    events = tmp_path / "events.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ravla_ur5e.rtde.loopback", "--host", host, "--events", str(events), "--tick-hz", "125"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 20.0)
        assert ready and "ready" in proc.stdout.readline(), "loopback controller did not start"
        yield host, events
    finally:
        proc.kill()
        proc.wait(timeout=5)


@pytest.fixture(scope="module")
def trained():
    """A MemoryStore whose ra-vla (tiny backbone, DiT head) is trained 2 steps per stage on the toy world."""
    import torch

    sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
    import toy_world as tw  # small structured demonstrations, no simulator

    import ravla.stages.encode as encode
    import ravla.stages.fit_policy as fit_policy
    import ravla.stages.fit_retriever as fit_retriever
    import ravla.stages.pretrain as pretrain
    from ravla.stages.context import StageContext

    torch.set_num_threads(1)
    train, held = ["reach-left", "reach-right"], ["visit-two"]
    store = tw.make_store(train, held, demos=2, context_demos=2)
    spec = tw.make_spec(
        train,
        held,
        steps=(2, 2, 2),
        methods=[{"name": "ra-vla", "grounding": {"kind": "pairwise", "k": 1}, "adherence": {}}],
    )
    for name, mod in (
        ("pretrain", pretrain),
        ("encode", encode),
        ("fit-retriever", fit_retriever),
        ("fit-policy", fit_policy),
    ):
        mod.run(StageContext(spec, store, name, _embodiment=tw.ToyEmbodiment()))
    return store
