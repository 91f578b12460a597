"""Latency of one action chunk vs the number of context segments K (paper figure 6).

With the policy's context hooks, chunks are generated for K = 1, 2, 4, 8 explicitly given
segments (drawn from the buffer), on observations from the rollouts, after a warm-up call per K:
pairwise grounding should stay flat, concatenation grow. A K the policy refuses is recorded with
its error, not measured.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ravla.embodiment import Observation
from ravla.evaluate.metrics import summary_stats
from ravla.evaluate.policy import ContextHooks

log = logging.getLogger(__name__)


def latency_by_k(
    policy: ContextHooks, observations: Sequence[Observation], ks: Sequence[int], runs: int, *, seed: int = 0
) -> dict[str, Any]:
    """{str(K): latency stats in ms (or {"error": ...})} over ``runs`` chunks per K."""
    if not observations or not ks or runs <= 0:
        return {}
    rng = np.random.default_rng(seed)
    n = policy.buffer_size()
    out: dict[str, Any] = {}
    for k in ks:
        if k > n:
            out[str(k)] = {"error": f"buffer has only {n} segments"}
            continue
        times = []
        try:
            for r in range(runs + 1):
                obs = observations[r % len(observations)]
                ids = rng.choice(n, size=k, replace=False).astype(np.int64)
                t0 = time.perf_counter()
                policy.act_with(obs, ids, seed=int(rng.integers(2**31 - 1)))
                if r:  # the first call per K warms up
                    times.append((time.perf_counter() - t0) * 1000)
        except Exception as exc:  # a head trained for one K may refuse another; that is a result too
            log.warning("latency at K=%d not measured: %s", k, exc)
            out[str(k)] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        out[str(k)] = summary_stats(times)
    return out
