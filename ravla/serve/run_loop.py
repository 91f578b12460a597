"""The control loop on a robot: observation → policy (in-process or through the server) → robot,
recording every episode into the episode store.

    results = run_episodes(env, policy, store, episodes=3, replan_every=8)

``policy`` is anything with ``infer(obs) -> {"actions": (h, A)}``, ``reset()`` and
``metadata()``: a loaded ``ravla`` Policy or a ``PolicyClient``. Each episode is appended as
``Episode(action (T, A), state (T, S), image.<cam> (T, H, W, 3))`` with ``source`` and ``split``
as given, so real runs become demonstrations or evaluation data. Ctrl-C stops the robot, records
the partial episode (``success=False``, ``extra.interrupted``) and re-raises; so does any other
error (e.g. the watchdog stopped the arm), with ``extra.error``.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

import numpy as np
from ravla_client import loop as robot_loop

from ravla.data.episode import IMAGE_PREFIX, Episode, EpisodeMeta
from ravla.errors import RavlaError

log = logging.getLogger(__name__)


def check_compatible(metadata: dict[str, Any], action_dim: int, state_dim: int, cameras: tuple[str, ...]) -> None:
    """The policy's spec must be the robot's: a mismatch is an error, never a silent reshape."""
    for name, want, got in (("action_dim", action_dim, metadata.get("action_dim")),
                            ("state_dim", state_dim, metadata.get("state_dim"))):
        if got is not None and int(got) != int(want):
            raise RavlaError(f"the policy's {name} is {got}, the robot's is {want}", where="--method")
    pc = metadata.get("cameras")
    if pc is not None and sorted(pc) != sorted(cameras):
        raise RavlaError(f"the policy sees cameras {list(pc)}, the robot has {list(cameras)}", where="embodiment.cameras")


def run_episode(env: Any, policy: Any, record: dict[str, list], *, max_steps: int, replan_every: int,
                stop: Callable[[], bool] | None = None) -> dict[str, Any]:
    """One episode, appending each step's action, state and images to ``record`` as it goes (so an
    interrupted episode keeps what it saw); returns stats. ``stop()`` true ends it early. The loop
    is ``ravla_client.run_episode``, the one a robot computer runs without ravla."""
    def keep(obs: dict[str, Any], action: np.ndarray) -> None:
        record.setdefault("state", []).append(np.asarray(obs["state"], dtype=np.float32))
        for cam, img in obs.get("images", {}).items():
            record.setdefault(IMAGE_PREFIX + cam, []).append(np.asarray(img, dtype=np.uint8))
        record.setdefault("action", []).append(action)

    return robot_loop.run_episode(env, policy, max_steps=max_steps, replan_every=replan_every, on_step=keep, stop=stop)


def _stack(record: dict[str, list]) -> dict[str, np.ndarray] | None:
    n = len(record.get("action", []))  # a step interrupted half-way has a state but no action
    if n == 0:
        return None
    return {k: np.stack(v[:n]) for k, v in record.items()}


def run_episodes(env: Any, policy: Any, store: Any, *, episodes: int = 1, max_steps: int | None = None,
                 replan_every: int = 8, split: str = "eval", source: str = "rollout", seed: int | None = None,
                 judge: Callable[[Any], tuple[bool, bool]] | None = None, on_stop: Callable[[str], None] | None = None,
                 extra: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Run and record ``episodes`` episodes; returns one summary per episode.

    judge(env) -> (success, subgoal) replaces the env's own predicates (an operator on a real arm).
    on_stop(reason) stops the robot when the loop is interrupted (the rtde arm's servoStop+stopScript).
    """
    max_steps = max_steps or env.task.max_steps
    results = []
    meta_extra = {"policy": policy.metadata().get("method"), "spec_hash": policy.metadata().get("spec_hash"),
                  **(extra or {})}
    for i in range(episodes):
        record: dict[str, list] = {}
        stats: dict[str, Any] = {}
        interrupted, failure = False, None
        try:
            stats = run_episode(env, policy, record, max_steps=max_steps, replan_every=replan_every)
        except KeyboardInterrupt:
            interrupted = True
            if on_stop is not None:
                on_stop("interrupted (Ctrl-C)")
            log.warning("episode %d interrupted after %d steps", i, len(record.get("action", [])))
        except Exception as exc:  # e.g. the watchdog stopped the arm: keep what was recorded, then raise
            interrupted, failure = True, exc
            if on_stop is not None:
                on_stop(f"error: {exc}")
        finally:
            try:
                env.close()
            except Exception as exc:
                log.warning("closing the environment failed: %s", exc)
        data = _stack(record)
        stats["steps"] = 0 if data is None else int(len(data["action"]))
        if judge is not None and not interrupted:
            success, subgoal = judge(env)
        else:
            success, subgoal = (False, False) if interrupted else (bool(env.success()), bool(env.subgoal()))
        index = None
        if data is not None and stats["steps"] > 0:
            meta = EpisodeMeta(task=env.task.id, instruction=env.task.instruction, source=source, split=split,
                               success=success, seed=seed,
                               extra={**meta_extra, **stats, "subgoal": subgoal, "interrupted": interrupted,
                                      "error": str(failure) if failure else None})
            with store.writer(wait=True, timeout=30):
                index = store.episodes.append(Episode(data, meta))
        results.append({"episode": index, "task": env.task.id, "success": success, "subgoal": subgoal,
                        "interrupted": interrupted, **stats})
        if failure is not None:
            raise failure
        if interrupted:
            raise KeyboardInterrupt
    return results
