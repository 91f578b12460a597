"""Scripted reference policies: the expert (an upper bound), random actions (what chance reaches)
and a do-nothing policy.

They fit the evaluation's :class:`~ravla.evaluate.policy.Policy` protocol and are built like any
policy factory, ``factory(embodiment) -> Policy``, so they run through the same rollouts,
workers and report as a trained method.
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np

from ravla.embodiment import Embodiment, Env, Expert, Observation
from ravla.errors import RavlaError


class ExpertPolicy:
    """The embodiment's scripted expert, with privileged access to the env (``attach``).

    It answers one action per call, so the rollout re-plans every step and the expert runs
    exactly as it does when it records demonstrations, whatever ``replan_every`` is.
    """

    def __init__(self, embodiment: Embodiment):
        self.embodiment = embodiment
        self._expert: Expert | None = None

    def attach(self, env: Env) -> None:
        self._expert = self.embodiment.expert(env)

    def reset(self) -> None:
        self._expert = None

    def infer(self, obs: Observation) -> dict[str, Any]:
        if self._expert is None:
            raise RuntimeError("ExpertPolicy.infer before attach(env)")
        return {"actions": np.asarray(self._expert.act(obs), dtype=np.float32)[None]}  # (1, A)

    def metadata(self) -> dict[str, Any]:
        return {"kind": "expert"}


class RandomPolicy:
    """Uniformly random actions inside the embodiment's ``action_range`` (its on/off dimensions,
    ``binary_actions``, at low or high), a fresh draw per step: the ``random`` reference row, what a
    policy that knows nothing reaches. One action per call, like the expert, so the draws do not
    depend on ``replan_every``; seeded per trial (``start_trial``) from the task and the seed, so a
    trial is the same for every run and worker and differs between seeds and tasks."""

    def __init__(self, embodiment: Embodiment):
        spec = embodiment.spec()
        if spec.action_range is None or len(spec.action_range) != spec.action_dim:
            raise RavlaError(
                f"the embodiment declares no action_range for its {spec.action_dim} action dimensions; "
                "the random reference draws inside it (EmbodimentSpec.action_range)",
                where="evaluate.random_reference",
            )
        self.low = np.array([lo for lo, _ in spec.action_range], dtype=np.float64)  # (A,)
        self.high = np.array([hi for _, hi in spec.action_range], dtype=np.float64)  # (A,)
        self.binary = np.array(spec.binary_actions, dtype=np.int64)
        self._rng = np.random.default_rng(0)

    def start_trial(self, task: str, seed: int) -> None:
        self._rng = np.random.default_rng([seed, zlib.crc32(task.encode())])

    def reset(self) -> None:
        pass

    def infer(self, obs: Observation) -> dict[str, Any]:
        a = self._rng.uniform(self.low, self.high)
        b = self.binary
        if b.size:
            a[b] = np.where(self._rng.random(b.size) < 0.5, self.low[b], self.high[b])
        return {"actions": a.astype(np.float32)[None]}  # (1, A)

    def metadata(self) -> dict[str, Any]:
        return {"kind": "random"}


class ZeroPolicy:
    """Outputs all-zero chunks (h, A): the robot holds still."""

    def __init__(self, embodiment: Embodiment, horizon: int = 16):
        self.action_dim = embodiment.spec().action_dim
        self.horizon = horizon

    def reset(self) -> None:
        pass

    def infer(self, obs: Observation) -> dict[str, Any]:
        return {"actions": np.zeros((self.horizon, self.action_dim), dtype=np.float32)}

    def metadata(self) -> dict[str, Any]:
        return {"kind": "zero"}
