"""What evaluation needs of a policy: a small protocol the real policy and scripted ones both fit.

Every policy has ``infer(obs) -> {"actions": (h, A), ...}`` and ``reset()`` (openpi's BasePolicy).
A policy that retrieves context may add, in its ``infer`` answer, ``"segments"`` ((K,) int64,
buffer rows of the retrieved segments, best first) and ``"scores"`` ((K,) float32). For the
relative contextual sensitivity S_ctx (paper table 3) it also exposes :class:`ContextHooks`:
retrieval alone, acting on explicitly given context, and the size of the buffer random context
is drawn from. Scripted reference policies that need privileged access to the environment (the
expert) implement ``attach(env)``, which the rollout calls after each reset; one that draws its own
randomness per trial (the random reference) implements ``start_trial(task, seed)``, called then too.
"""

from __future__ import annotations

from typing import Any, Protocol, TypeGuard, runtime_checkable

import numpy as np

from ravla.embodiment import Env, Observation


@runtime_checkable
class Policy(Protocol):
    def infer(self, obs: Observation) -> dict[str, Any]:
        """``{"actions": float32 (h, action_dim)}``, optionally ``"segments"`` (K,), ``"scores"`` (K,)."""
        ...

    def reset(self) -> None: ...


@runtime_checkable
class ContextHooks(Protocol):
    """What S_ctx needs: retrieve, then act on a given context with fixed noise."""

    def buffer_size(self) -> int:
        """Segments in the buffer that ``act_with`` draws its context from."""
        ...

    def retrieve(self, obs: Observation) -> np.ndarray:
        """(K,) int64 buffer rows of the retrieved segments, best first."""
        ...

    def act_with(self, obs: Observation, segments: np.ndarray, *, seed: int) -> np.ndarray:
        """Action chunk (h, action_dim) for context ``segments`` (K,); ``seed`` fixes the noise."""
        ...


@runtime_checkable
class Attachable(Protocol):
    def attach(self, env: Env) -> None: ...


@runtime_checkable
class TrialSeeded(Protocol):
    def start_trial(self, task: str, seed: int) -> None: ...


def has_context(policy: Any) -> TypeGuard[ContextHooks]:
    return isinstance(policy, ContextHooks)
