"""Demonstration slicing (appendix B): windows of horizon h every s steps, padded and masked.

An episode of T steps yields segments at t = 0, s, 2s, ... while t < T. A segment's chunk is
``action[t : t + h]``; past the episode's end it is padded with the last action and its mask is
False there, so attention and losses can ignore the padding.
"""

from __future__ import annotations

import numpy as np


def segment_starts(length: int, horizon: int, stride: int) -> np.ndarray:
    """First steps of the segments of an episode of ``length`` steps: (n_segments,) int64."""
    if length <= 0:
        return np.zeros(0, dtype=np.int64)
    return np.arange(0, length, stride, dtype=np.int64)


def slice_chunks(actions: np.ndarray, starts: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Action chunks and masks for segments starting at ``starts``.

    actions: (T, A) → chunks (n, horizon, A) float32, mask (n, horizon) bool.
    """
    T = actions.shape[0]
    idx = starts[:, None] + np.arange(horizon)[None, :]  # (n, h)
    mask = idx < T
    chunks = actions[np.minimum(idx, T - 1)].astype(np.float32)
    return chunks, mask
