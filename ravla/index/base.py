"""Top-K search over the context buffer's keys (inner product = cosine on unit keys).

Built as ``Index(options, dim=key_dim)``. Ids are row numbers of the keys in the order added; a
query with fewer than k keys to return pads with id −1 and score −inf.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class Index(ABC):
    @abstractmethod
    def add(self, keys: np.ndarray) -> None:
        """keys: (N, dim) float32, appended after those already added."""

    @abstractmethod
    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """queries: (B, dim) float32 → scores (B, k) float32 (descending), ids (B, k) int64."""

    @abstractmethod
    def __len__(self) -> int: ...


def pad_results(scores: np.ndarray, ids: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad (B, k') results with −inf / −1 to (B, k)."""
    B, got = ids.shape
    if got >= k:
        return scores[:, :k].astype(np.float32), ids[:, :k].astype(np.int64)
    s = np.full((B, k), -np.inf, dtype=np.float32)
    i = np.full((B, k), -1, dtype=np.int64)
    s[:, :got], i[:, :got] = scores, ids
    return s, i
