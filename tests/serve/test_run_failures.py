"""How the run loop keeps a failed episode: on the twin (no hold action), with a real store."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from nearest_policy import NearestPolicy

from ravla.serve.run_loop import EpisodeFailed, _stack, run_episodes

CAMS = ("agentview", "wrist")


def _twin_env():
    from ravla.registry import registry

    cls = registry().get("embodiments", "ur5e")
    return cls(cls.Options(image_size=16)).make_env("close-drawer", 0)


class NanAfter(NearestPolicy):
    """NearestPolicy whose answers from call ``n`` on are NaN."""

    def __init__(self, n: int):
        super().__init__(scale=0.005, cameras=CAMS, image_size=(16, 16))
        self.n = n

    def infer(self, obs: dict) -> dict:
        out = super().infer(obs)
        if self.calls >= self.n:
            out["actions"][:] = np.nan
        return out


def test_a_step_with_a_non_finite_recorded_value_ends_the_kept_episode_before_it():
    record = {
        "action": [np.zeros(7, np.float32)] * 5,
        "state": [np.zeros(13, np.float32)] * 3 + [np.full(13, np.nan, np.float32)] + [np.zeros(13, np.float32)],
        "image.wrist": [np.zeros((4, 4, 3), np.uint8)] * 6,
    }  # one more frame than actions: a half step
    data, dropped = _stack(record)
    assert {k: len(v) for k, v in data.items()} == {"action": 3, "state": 3, "image.wrist": 3} and dropped == 2
    data, dropped = _stack({"action": [np.full(7, np.inf, np.float32)], "state": [np.zeros(13, np.float32)]})
    assert data is None and dropped == 1


def test_the_twin_keeps_the_executed_steps_of_a_nan_episode_marked_failed():
    from ravla.store.memory import MemoryStore

    store = MemoryStore(MemoryStore.Options())
    with pytest.raises(EpisodeFailed) as err:
        run_episodes(_twin_env(), NanAfter(3), store, max_steps=20, replan_every=4, split="other")
    assert str(err.value).startswith("the policy returned a NaN action at step 8")
    assert str(err.value).endswith("the 8 step(s) recorded are kept as episode 0, marked failed")
    ep = store.episodes.get(0)
    # the twin has no hold action: the 8 executed steps, none of the NaN chunk
    assert len(ep) == 8 and ep.meta.success is False and ep.meta.extra["held"] is False
    assert ep.meta.extra["failure"] == "non-finite action" and np.isfinite(ep.data["action"]).all()


def test_a_store_that_refuses_the_partial_episode_does_not_hide_the_cause():
    from ravla.store.memory import MemoryStore

    store = MemoryStore(MemoryStore.Options())
    with pytest.raises(EpisodeFailed) as err:  # the store's validation refuses the split
        run_episodes(_twin_env(), NanAfter(2), store, max_steps=20, replan_every=4, split="bogus")
    msg = str(err.value)
    assert msg.startswith("the policy returned a NaN action at step 4"), msg
    assert "the partial episode could not be stored (" in msg and "unknown split 'bogus'" in msg
    assert len(store.episodes) == 0


def test_ravla_run_refuses_an_unknown_split_before_anything_moves(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ravla.cli",
            "run",
            str(tmp_path / "no-spec.yaml"),
            "--robot",
            "sim",
            "--method",
            "ra-vla",
            "--split",
            "bogus",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert (
        proc.stderr.strip().splitlines()[-1]
        == "error: --split: unknown split 'bogus'; choices: train, context, eval, other"
    )
