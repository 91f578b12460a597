"""Behavioural pairs (appendix B): DTW over two demonstrations' action sequences.

The warping path matches steps (i, j) of demonstrations a and b; a segment of a starting at t_a
is paired with the segment of b whose start is nearest to the step DTW matches t_a to. Those are
the positives of the behavioural alignment loss; every other segment of the batch is a negative.
"""

from __future__ import annotations

import numpy as np
from dtaidistance import dtw_ndim


def warping_path(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """DTW path between action sequences a (Ta, A) and b (Tb, A): (L, 2) int64 of (i, j).

    Uses dtaidistance's C implementation (``use_c=True``; its default pure-Python path is ~500x
    slower).
    """
    a = np.ascontiguousarray(a, dtype=np.double)
    b = np.ascontiguousarray(b, dtype=np.double)
    path = dtw_ndim.warping_path(a, b, use_c=True)
    return np.asarray(path, dtype=np.int64)


def aligned_pairs(a: np.ndarray, b: np.ndarray, starts_a: np.ndarray, starts_b: np.ndarray) -> np.ndarray:
    """Positive segment pairs between two demonstrations: (n_a, 2) int64 of (seg_a, seg_b).

    For every segment of a (by index into ``starts_a``), the segment of b (index into
    ``starts_b``) whose start is closest to the mean step of b that DTW matches a's start to.
    """
    path = warping_path(a, b)
    out = np.empty((len(starts_a), 2), dtype=np.int64)
    for k, t in enumerate(starts_a):
        j = path[path[:, 0] == t, 1].mean()
        out[k] = (k, int(np.abs(starts_b - j).argmin()))
    return out
