"""Relative contextual sensitivity (paper section 5.3, table 3).

    S_ctx = ‖π(V_t, L, D_ret) − π(V_t, L, D_rand)‖ / ‖π(V_t, L, D_ret)‖

for one observation: the chunk predicted with the retrieved context against the chunk predicted
with as many segments drawn at random from the buffer (excluding the retrieved ones), both with
the same denoising noise so that only the context differs. The norm is the Frobenius norm of the
(h, action_dim) chunk; S_ctx is the mean over samples (the paper averages over 1,000). A policy
that ignores its context scores exactly 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ravla.embodiment import Observation
from ravla.evaluate.metrics import summary_stats
from ravla.evaluate.policy import ContextHooks

EPS = 1e-8  # guards the ratio where the retrieved-context chunk is all zeros


def random_context(n: int, retrieved: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """As many buffer rows as ``retrieved`` (K,), drawn uniformly without the retrieved ones."""
    k = len(retrieved)
    pool = np.setdiff1d(np.arange(n), retrieved)
    if len(pool) < k:  # a buffer barely larger than K: allow repeats of the retrieved rows
        pool = np.arange(n)
    return rng.choice(pool, size=k, replace=len(pool) < k).astype(np.int64)


def contextual_sensitivity(
    policy: ContextHooks, observations: Sequence[Observation], samples: int, *, seed: int = 0
) -> dict[str, Any]:
    """S_ctx over ``samples`` (observation, random context) pairs, observations reused in turn.

    Each observation gets one noise seed and ``ceil(samples / len(observations))`` random contexts,
    so the retrieved-context chunk is computed once per observation.
    """
    if not observations:
        return {"n": 0, "mean": None}
    rng = np.random.default_rng(seed)
    n = policy.buffer_size()
    per_obs = math.ceil(samples / len(observations))
    values: list[float] = []
    for obs in observations:
        if len(values) >= samples:
            break
        retrieved = np.asarray(policy.retrieve(obs), dtype=np.int64)
        noise = int(rng.integers(2**31 - 1))
        a_ret = np.asarray(policy.act_with(obs, retrieved, seed=noise), dtype=np.float64)
        denom = max(float(np.linalg.norm(a_ret)), EPS)
        for _ in range(min(per_obs, samples - len(values))):
            a_rand = np.asarray(policy.act_with(obs, random_context(n, retrieved, rng), seed=noise), dtype=np.float64)
            values.append(float(np.linalg.norm(a_ret - a_rand)) / denom)
    stats = summary_stats(values)
    arr = np.asarray(values)
    stats["std"] = float(arr.std())
    stats["observations"] = min(len(observations), math.ceil(len(values) / per_obs))
    return stats
