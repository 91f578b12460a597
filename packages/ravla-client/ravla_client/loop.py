"""The robot-side control loop: observe, ask for a chunk, execute part of it, ask again.

    stats = run_episode(env, policy, max_steps=300, replan_every=8, hz=10.0)

``env`` is anything with ``reset() -> obs`` and ``step(action (A,)) -> obs``; ``policy`` anything
with ``infer(obs) -> {"actions": (h, A)}`` and ``reset()`` (a ``PolicyClient``, a loaded ravla
policy). ``on_step(obs, action)`` sees every step before the action is applied, so a recorder
called from it keeps what an interrupted episode saw.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ravla_client.errors import RavlaError


def run_episode(
    env: Any,
    policy: Any,
    *,
    max_steps: int,
    replan_every: int = 8,
    hz: float | None = None,
    on_step: Callable[[dict[str, Any], np.ndarray], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """One episode of at most ``max_steps`` steps; returns the inference-latency stats.

    ``replan_every`` actions of each chunk run before the next inference (fewer if the chunk is
    shorter); ``hz`` paces the steps (None: as fast as the policy and the robot go); ``stop()``
    true ends the episode early. A non-finite chunk stops the loop before any of it is applied.
    """
    if replan_every < 1:
        raise RavlaError(f"replan_every must be at least 1, got {replan_every}", where="replan_every")
    period = 1.0 / hz if hz else 0.0
    obs = env.reset()
    policy.reset()
    latencies: list[float] = []
    chunk, used, steps = None, 0, 0
    next_tick = time.perf_counter()
    for steps in range(1, max_steps + 1):
        if chunk is None or used >= min(replan_every, len(chunk)):
            t0 = time.perf_counter()
            chunk = np.asarray(policy.infer(obs)["actions"], dtype=np.float32)  # (h, A)
            latencies.append(time.perf_counter() - t0)
            if chunk.ndim != 2 or len(chunk) == 0:
                raise RavlaError(f"the policy returned actions of shape {chunk.shape}; a chunk is (h, A)")
            if not np.isfinite(chunk).all():  # never hand the robot NaN: stop here, naming the policy
                raise RavlaError(
                    f"the policy returned a non-finite action chunk at step {steps - 1}; "
                    "nothing of it was sent to the robot"
                )
            used = 0
        action = chunk[used]
        used += 1
        if on_step is not None:
            on_step(obs, action)
        obs = env.step(action)
        if stop is not None and stop():
            break
        if period:  # hold the rate; a step that overran shifts the schedule rather than bursting after it
            next_tick = max(next_tick + period, time.perf_counter())
            time.sleep(max(0.0, next_tick - time.perf_counter()))
    lat = np.array(latencies) if latencies else np.zeros(1)
    return {
        "steps": steps,
        "infer_calls": len(latencies),
        "infer_median_s": float(np.median(lat)),
        "infer_p99_s": float(np.quantile(lat, 0.99)),
    }
