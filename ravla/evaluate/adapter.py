"""The trained policy (``ravla.load_policy``, ``ravla.policy.policy.Policy``) seen through the
evaluation's protocol.

Its ``infer(obs)`` already answers ``actions``, ``segment_ids`` (buffer rows, best first) and
``segment_tasks``; ``infer(obs, context=rows)`` acts on explicit context. Its denoising noise comes
from a generator that ``reset()`` re-seeds with ``policy.seed``, so ``act_with(..., seed=s)`` sets
the seed and resets before each call: two calls with the same seed differ only in their context,
as S_ctx requires. The hooks speak in positions 0..n−1 of the loaded buffer (``policy.rows``
maps them to buffer rows).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ravla.embodiment import Observation
from ravla.evaluate.alignment import KeyedSegments


class PlainPolicy:
    """A loaded policy that uses no context (vanilla): infer / reset only."""

    def __init__(self, policy: Any):
        self.policy = policy

    def infer(self, obs: Observation) -> dict[str, Any]:
        return self.policy.infer(obs)

    def reset(self) -> None:
        self.policy.reset()

    def metadata(self) -> dict[str, Any]:
        return self.policy.metadata()


class EvalPolicy(PlainPolicy):
    """A loaded policy that retrieves: infer/reset plus the context hooks."""

    def __init__(self, policy: Any):
        super().__init__(policy)
        self._seen = -1  # len(policy.rows) the position map below was built for

    def _refresh(self) -> None:
        """Positions follow the policy's buffer, which ``add_episode`` can grow after wrapping."""
        if len(self.policy.rows) != self._seen:
            self._rows = np.asarray(self.policy.rows, dtype=np.int64)  # (n,) buffer row of each position
            self._pos = {int(r): i for i, r in enumerate(self._rows)}
            self._seen = len(self._rows)

    # -- context hooks ---------------------------------------------------------------------------
    def buffer_size(self) -> int:
        self._refresh()
        return len(self._rows)

    def retrieve(self, obs: Observation) -> np.ndarray:
        self._refresh()
        rows = np.asarray(self.policy.infer(obs)["segment_ids"], dtype=np.int64).reshape(-1)
        return np.array([self._pos[int(r)] for r in rows if r >= 0], dtype=np.int64)

    def act_with(self, obs: Observation, segments: np.ndarray, *, seed: int) -> np.ndarray:
        self._refresh()
        keep = self.policy.seed
        self.policy.seed = int(seed)
        self.policy.reset()
        try:
            out = self.policy.infer(obs, context=self._rows[np.asarray(segments, dtype=np.int64)])
        finally:
            self.policy.seed = keep
            self.policy.reset()
        return np.asarray(out["actions"], dtype=np.float32)

    def keyed_segments(self) -> KeyedSegments | None:
        """The loaded buffer's retrieval keys and provenance, for retrieval alignment accuracy."""
        table = self.policy.table
        if table is None or len(table) == 0:
            return None
        keys = table.keys.numpy() if hasattr(table.keys, "numpy") else np.asarray(table.keys)
        return KeyedSegments(
            keys=np.asarray(keys, dtype=np.float32),
            episode=np.asarray(table.episode),
            t=np.asarray(table.t),
            task=np.asarray(table.task).astype(str),
        )


def adapt(policy: Any) -> EvalPolicy | PlainPolicy:
    if getattr(policy, "k", 0) and getattr(policy, "table", None) is not None:
        return EvalPolicy(policy)
    return PlainPolicy(policy)
