"""The trained policy (``ravla.load_policy``) seen through the evaluation's protocol.

The composed policy answers ``infer(obs)`` and ``reset()`` itself; this adapter adds what S_ctx
and retrieval alignment need where the policy offers it, and passes everything else through.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ravla.embodiment import Observation


class EvalPolicy:
    """Wraps a loaded policy; exposes :class:`~ravla.evaluate.policy.ContextHooks` when it can."""

    def __init__(self, policy: Any):
        self.policy = policy

    def infer(self, obs: Observation) -> dict[str, Any]:
        out = dict(self.policy.infer(obs))
        segs = out.get("segments")
        tasks = self._segment_tasks(segs)
        if tasks is not None:
            out["segment_tasks"] = tasks
        return out

    def reset(self) -> None:
        self.policy.reset()

    def metadata(self) -> dict[str, Any]:
        meta = getattr(self.policy, "metadata", None)
        return meta() if callable(meta) else {}

    # -- context hooks ---------------------------------------------------------------------------
    def buffer(self) -> Any:
        b = getattr(self.policy, "buffer", None)
        return b() if callable(b) else b

    def buffer_size(self) -> int:
        return len(self.buffer())

    def retrieve(self, obs: Observation) -> np.ndarray:
        got = self.policy.retrieve(obs)
        ids = got["segments"] if isinstance(got, dict) else got[0] if isinstance(got, tuple) else got
        return np.asarray(ids, dtype=np.int64).reshape(-1)

    def act_with(self, obs: Observation, segments: np.ndarray, *, seed: int) -> np.ndarray:
        out = self.policy.infer(obs, context=np.asarray(segments, dtype=np.int64), seed=seed)
        return np.asarray(out["actions"], dtype=np.float32)

    def _segment_tasks(self, segs: Any) -> list[str] | None:
        if segs is None:
            return None
        b = self.buffer()
        if b is None:
            return None
        return [str(b.task[int(i)]) for i in np.asarray(segs).reshape(-1)]


class _Plain:
    """A loaded policy without retrieval hooks: infer / reset only."""

    def __init__(self, policy: Any):
        self.policy = policy

    def infer(self, obs: Observation) -> dict[str, Any]:
        return self.policy.infer(obs)

    def reset(self) -> None:
        self.policy.reset()

    def metadata(self) -> dict[str, Any]:
        meta = getattr(self.policy, "metadata", None)
        return meta() if callable(meta) else {}


def adapt(policy: Any) -> Any:
    if callable(getattr(policy, "retrieve", None)) and getattr(policy, "buffer", None) is not None:
        return EvalPolicy(policy)
    return _Plain(policy)
