"""Scripted reference policies: the expert (an upper bound) and a do-nothing policy (a floor).

They fit the evaluation's :class:`~ravla.evaluate.policy.Policy` protocol and are built like any
policy factory, ``factory(embodiment) -> Policy``, so they run through the same rollouts,
workers and report as a trained method.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ravla.embodiment import Embodiment, Env, Expert, Observation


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
