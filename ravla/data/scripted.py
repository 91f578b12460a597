"""Demonstrations from an embodiment's scripted expert (source kind ``scripted``).

For each task, the embodiment's expert is rolled out at seeds ``seed_base``, ``seed_base + 1``, ...
until ``per_task`` episodes succeed or ``per_task * max_attempts_per_demo`` seeds were tried.
Failed rollouts are discarded and counted (``stats()``), never yielded. An episode ends at the
first step after which the task's success predicate holds, or at the task's ``max_steps``.

With ``precheck`` (the default when rendering), each seed is first rolled out physics only and
rendered only if that succeeded: rendering never changes the physics, and the expert reads state,
so the rendered rollout repeats it; a failing seed then costs a physics-only rollout (about 10x
cheaper in MuJoCo scenes) instead of a rendered one. A rendered rollout that fails anyway is
discarded like any other, with a warning.

Arrays of one episode (T control steps; the observation at step t is the one before action t):

    action          float32 (T, action_dim)
    state           float32 (T, state_dim)
    image.<camera>  uint8   (T, H, W, 3)
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import numpy as np
from pydantic import Field

from ravla.data.episode import IMAGE_PREFIX, Episode, EpisodeMeta
from ravla.embodiment import Embodiment, Env, Expert
from ravla.errors import RavlaError
from ravla.registry import Options as PluginOptions

log = logging.getLogger(__name__)


def rollout(env: Env, expert: Expert, *, max_steps: int | None = None) -> tuple[dict[str, np.ndarray], bool]:
    """Run ``expert`` on a fresh ``env.reset()``; returns the episode's arrays and its success."""
    limit = max_steps or env.task.max_steps
    obs = env.reset()
    actions, states = [], []
    images: dict[str, list[np.ndarray]] = {c: [] for c in obs["images"]}
    ok = False
    for _ in range(limit):
        action = np.asarray(expert.act(obs), dtype=np.float32)
        actions.append(action)
        states.append(np.asarray(obs["state"], dtype=np.float32))
        for cam, img in obs["images"].items():
            images[cam].append(img)
        obs = env.step(action)
        if env.success():
            ok = True
            break
    data = {"action": np.stack(actions), "state": np.stack(states)}
    for cam, frames in images.items():
        data[IMAGE_PREFIX + cam] = np.stack(frames).astype(np.uint8)
    return data, ok


class ScriptedSource:
    """Rolls out ``embodiment.expert(env)`` and yields its successful episodes."""

    class Options(PluginOptions):
        demos_per_task: int = Field(20, ge=1)  # successful demonstrations per training task
        max_attempts_per_demo: int = Field(3, ge=1)  # seeds tried per wanted demo before giving up on a task
        render: bool = True  # False stores no images (physics-only, for quick checks)
        precheck: bool = True  # render a seed only after a physics-only rollout of it succeeded

    def __init__(
        self, options: ScriptedSource.Options | None = None, *, embodiment: Embodiment | None = None, **context: Any
    ):
        if embodiment is None:
            raise RavlaError("the scripted source needs an embodiment with experts", where="source")
        self.options = options or ScriptedSource.Options()
        self.embodiment = embodiment
        self._stats: dict[str, dict[str, int]] = {}

    def episodes(self, tasks: list[str], *, split: str, per_task: int, seed_base: int) -> Iterator[Episode]:
        known = self.embodiment.tasks()
        checked = self.options.render and self.options.precheck
        for task in tasks:
            if task not in known:
                raise RavlaError(f"unknown task '{task}'; tasks: {', '.join(known)}", where="tasks")
            stats = self._stats.setdefault(task, {"kept": 0, "discarded": 0})
            kept, seed = 0, seed_base
            attempts = per_task * self.options.max_attempts_per_demo
            while kept < per_task and seed < seed_base + attempts:
                if checked and not self._run(task, seed, render=False)[1]:
                    stats["discarded"] += 1
                    log.info("scripted %s seed %d failed (physics-only precheck); discarded", task, seed)
                    seed += 1
                    continue
                data, ok = self._run(task, seed, render=self.options.render)
                if ok:
                    kept += 1
                    stats["kept"] += 1
                    info = known[task]
                    yield Episode(
                        data,
                        EpisodeMeta(
                            task=task,
                            instruction=info.instruction,
                            source="scripted",
                            split=split,
                            success=True,
                            seed=seed,
                        ),
                    )
                else:
                    stats["discarded"] += 1
                    (log.warning if checked else log.info)(
                        "scripted %s seed %d failed after %d steps%s; discarded",
                        task,
                        seed,
                        len(data["action"]),
                        " (rendered, after a successful physics-only precheck)" if checked else "",
                    )
                seed += 1
            if kept < per_task:
                log.warning(
                    "scripted %s: only %d of %d demonstrations succeeded in %d attempts", task, kept, per_task, attempts
                )

    def _run(self, task: str, seed: int, *, render: bool) -> tuple[dict[str, np.ndarray], bool]:
        env = self.embodiment.make_env(task, seed, render=render)
        try:
            return rollout(env, self.embodiment.expert(env))
        finally:
            env.close()

    def stats(self) -> dict[str, dict[str, int]]:
        return {t: dict(s) for t, s in self._stats.items()}
