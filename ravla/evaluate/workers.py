"""Rollouts of one method over many (task, seed) trials, in-process or in worker processes.

``workers == 1`` runs in this process. Otherwise a ``spawn`` pool (fork is unsafe beside torch's
and MuJoCo's threads) builds, once per process, the embodiment from its spec section and the
policy from a picklable factory ``factory(embodiment) -> Policy``; each job then makes its env,
rolls out and returns a :class:`RolloutResult`. Torch in each worker gets ``cores // workers``
threads so the workers do not oversubscribe the machine.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from ravla.embodiment import Embodiment
from ravla.evaluate.policy import Policy
from ravla.evaluate.rollout import RolloutResult, rollout

log = logging.getLogger(__name__)

PolicyFactory = Callable[[Embodiment], Policy]


@dataclass(frozen=True)
class Job:
    task: str
    seed: int
    record_video: bool = False
    keep_observations: int = 0  # observations kept for S_ctx


@dataclass(frozen=True)
class RolloutSettings:
    replan_every: int
    max_steps: int | None = None
    video_stride: int = 2
    threads: int = 1  # torch intra-op threads in each worker process


def build_embodiment(section: dict[str, Any]) -> Embodiment:
    from ravla.registry import registry

    reg = registry()
    return reg.build("embodiments", reg.options("embodiments", section, where="embodiment"))


def run_job(embodiment: Embodiment, policy: Policy, job: Job, settings: RolloutSettings) -> RolloutResult:
    env = embodiment.make_env(job.task, job.seed, render=True)
    try:
        return rollout(env, policy, seed=job.seed, replan_every=settings.replan_every,
                       max_steps=settings.max_steps, record_video=job.record_video,
                       video_stride=settings.video_stride, keep_observations=job.keep_observations)
    finally:
        env.close()


# -- worker process state (spawn: one embodiment and one policy per process) -------------------
_worker: dict[str, Any] = {}


def _init(section: dict[str, Any], factory: PolicyFactory, settings: RolloutSettings, threads: int) -> None:
    os.environ.setdefault("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # a scripted policy needs no torch
        pass
    embodiment = build_embodiment(section)
    _worker.update(embodiment=embodiment, policy=factory(embodiment), settings=settings)


def _work(job: Job) -> RolloutResult:
    return run_job(_worker["embodiment"], _worker["policy"], job, _worker["settings"])


def run_trials(
    jobs: list[Job],
    factory: PolicyFactory,
    settings: RolloutSettings,
    *,
    embodiment_section: dict[str, Any],
    embodiment: Embodiment | None = None,
    workers: int = 1,
    progress: Callable[..., Iterable[Any]] | None = None,
    desc: str = "rollouts",
) -> list[RolloutResult]:
    """Every job's result, in the order of ``jobs``."""
    progress = progress or (lambda it, total=None, desc="": it)
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        emb = embodiment or build_embodiment(embodiment_section)
        policy = factory(emb)
        stream: Iterator[tuple[int, RolloutResult]] = ((i, run_job(emb, policy, j, settings)) for i, j in enumerate(jobs))
        return _collect(stream, len(jobs), progress, desc)
    threads = settings.threads
    with mp.get_context("spawn").Pool(workers, initializer=_init,
                                      initargs=(embodiment_section, factory, settings, threads)) as pool:
        stream = pool.imap_unordered(_indexed, list(enumerate(jobs)))
        return _collect(stream, len(jobs), progress, desc)


def _indexed(item: tuple[int, Job]) -> tuple[int, RolloutResult]:
    return item[0], _work(item[1])


def _collect(stream: Iterator[tuple[int, RolloutResult]], total: int,
             progress: Callable[..., Iterable[Any]], desc: str) -> list[RolloutResult]:
    out: list[RolloutResult | None] = [None] * total
    t0 = time.perf_counter()
    done = 0
    for i, res in progress(stream, total=total, desc=desc):
        out[i] = res
        _keep_video_candidates(out, i)
        done += 1
        if done == total or done % max(1, total // 10) == 0:
            elapsed = time.perf_counter() - t0
            left = elapsed / done * (total - done)
            log.info("%s: %d/%d trials, %.0f s elapsed, about %.0f s left", desc, done, total, elapsed, left)
    return [r for r in out if r is not None]


def _keep_video_candidates(out: list[RolloutResult | None], i: int) -> None:
    """Frames are kept only for the lowest-seed success and failure of each task (the report's
    videos); the others are dropped as results arrive, so memory stays small for long evaluations."""
    new = out[i]
    if new is None or new.frames is None:
        return
    key = (new.trial.task, new.trial.success)
    for j, old in enumerate(out):
        if j == i or old is None or old.frames is None or (old.trial.task, old.trial.success) != key:
            continue
        if old.trial.seed < new.trial.seed:
            new.frames = None
        else:
            old.frames = None
        return
