"""ravla_client's robot-side loop and BasePolicy: replanning, pacing, early stop, a non-finite chunk
never applied; driven through the real server and client."""

from __future__ import annotations

import time

import numpy as np
import pytest
from nearest_policy import ACTION_DIM, H, observation

from ravla_client import BasePolicy, PolicyClient, RavlaError, run_episode

pytestmark = pytest.mark.timeout(60)


class PointEnv:
    """A point that moves by each action's first 13 entries (zero-padded): the state is where it is."""

    def __init__(self):
        self.applied: list[np.ndarray] = []

    def reset(self) -> dict:
        self.state = np.zeros(13, np.float32)
        self.applied = []
        return self._obs()

    def step(self, action: np.ndarray) -> dict:
        self.applied.append(action.copy())
        self.state = self.state + np.pad(action, (0, 13 - len(action))) * 0.01
        return self._obs()

    def _obs(self) -> dict:
        return {**observation(state=self.state.copy()), "images": observation()["images"]}


def test_the_loop_replans_every_n_actions_through_the_server(server, policy):
    env, seen = PointEnv(), []
    with PolicyClient(server.url) as client:
        assert isinstance(client, BasePolicy)
        stats = run_episode(env, client, max_steps=10, replan_every=3, on_step=lambda o, a: seen.append((o, a)))
    assert stats["steps"] == 10 and stats["infer_calls"] == 4  # steps 0, 3, 6, 9
    assert policy.calls == 4 and policy.resets == 1
    assert len(seen) == len(env.applied) == 10
    for (_obs, a), applied in zip(seen, env.applied, strict=True):
        np.testing.assert_array_equal(a, applied)
    # on_step saw the observation the action was chosen for, before the step moved the point
    np.testing.assert_array_equal(seen[0][0]["state"], np.zeros(13, np.float32))
    np.testing.assert_allclose(seen[1][0]["state"][:ACTION_DIM], env.applied[0] * 0.01, rtol=1e-6)
    # a chunk of H actions with replan_every > H is replanned when it runs out
    stats = run_episode(PointEnv(), policy, max_steps=2 * H, replan_every=100)
    assert stats["infer_calls"] == 2


def test_hz_paces_the_steps_and_stop_ends_the_episode(policy):
    t0 = time.perf_counter()
    stats = run_episode(PointEnv(), policy, max_steps=10, replan_every=4, hz=50.0)
    took = time.perf_counter() - t0
    assert stats["steps"] == 10 and took >= 9 / 50.0, took
    env = PointEnv()
    stats = run_episode(env, policy, max_steps=50, stop=lambda: len(env.applied) >= 5)
    assert stats["steps"] == 5 and len(env.applied) == 5


class NanPolicy(BasePolicy):
    def infer(self, obs: dict) -> dict:
        return {"actions": np.full((H, ACTION_DIM), np.nan, np.float32)}


def test_a_non_finite_chunk_stops_the_loop_before_anything_is_applied():
    env = PointEnv()
    with pytest.raises(RavlaError, match="non-finite action chunk at step 0"):
        run_episode(env, NanPolicy(), max_steps=5)
    assert env.applied == []
    with pytest.raises(RavlaError, match="replan_every must be at least 1"):
        run_episode(env, NanPolicy(), max_steps=5, replan_every=0)


def test_base_policy_is_infer_reset_metadata():
    with pytest.raises(TypeError, match="infer"):
        BasePolicy()  # infer is the one abstract method
    p = NanPolicy()
    assert p.reset() is None and p.metadata() == {}
