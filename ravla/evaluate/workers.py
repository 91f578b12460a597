"""Rollouts of one method over many (task, seed) trials, in-process or in worker processes.

``workers == 1`` runs in this process. Otherwise a worker pool (``ravla.pool``: local ``spawn``
processes, or Ray actors with ``evaluate.backend: ray``) builds, once per worker, the embodiment
from its spec section and the policy from a picklable factory ``factory(embodiment) -> Policy``;
each job then makes its env, rolls out and returns a :class:`RolloutResult`. Torch in each worker
gets ``threads`` threads so the workers do not oversubscribe the machine. A trial's result
depends on its (task, seed) only, so every backend gives the same results.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from ravla.embodiment import Embodiment
from ravla.evaluate.policy import Policy
from ravla.evaluate.rollout import RolloutResult, rollout
from ravla.pool import Backend, WorkerPool

log = logging.getLogger(__name__)

PolicyFactory = Callable[[Embodiment], Policy]


@dataclass(frozen=True)
class Job:
    task: str
    seed: int
    record_video: bool = False
    keep_observations: int = 0  # observations kept for S_ctx
    keep_frames: bool = False  # a rollout the viewer keeps: its frames whatever the outcome, its chunk records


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
        result = rollout(
            env,
            policy,
            seed=job.seed,
            replan_every=settings.replan_every,
            max_steps=settings.max_steps,
            record_video=job.record_video,
            video_stride=settings.video_stride,
            keep_observations=job.keep_observations,
            record_chunks=job.keep_frames,
        )
    finally:
        env.close()
    result.keep_frames = job.keep_frames
    return result


# -- worker processes (spawn): one embodiment per process, the policy of the method at hand ---------
_worker: dict[str, Any] = {}


def _init(section: dict[str, Any], threads: int) -> None:
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # a scripted policy needs no torch
        pass
    _worker["embodiment"] = build_embodiment(section)


def _work(item: tuple[int, Job, str, PolicyFactory, RolloutSettings]) -> tuple[int, RolloutResult]:
    i, job, key, factory, settings = item
    if _worker.get("key") != key:  # a new method: drop the last one's policy, build this one's once
        _worker.pop("policy", None)
        _worker["policy"] = factory(_worker["embodiment"])
        _worker["key"] = key
    return i, run_job(_worker["embodiment"], _worker["policy"], job, settings)


class RolloutPool:
    """Workers kept across methods (``with RolloutPool(...) as pool``), so each worker starts
    (imports torch and MuJoCo, builds the embodiment) once per evaluation, not per method."""

    def __init__(
        self,
        workers: int,
        embodiment_section: dict[str, Any],
        threads: int = 1,
        *,
        backend: Backend = "local",
        address: str | None = None,
    ):
        self.workers = workers
        self._pool = WorkerPool(
            workers, _init, (embodiment_section, threads), backend=backend, address=address, where="evaluate.backend"
        )

    def __enter__(self) -> RolloutPool:
        self._pool.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._pool.__exit__(*exc)

    def imap(
        self, items: list[tuple[int, Job, str, PolicyFactory, RolloutSettings]]
    ) -> Iterator[tuple[int, RolloutResult]]:
        return self._pool.imap_unordered(_work, items)


def run_trials(
    jobs: list[Job],
    factory: PolicyFactory,
    settings: RolloutSettings,
    *,
    embodiment_section: dict[str, Any],
    embodiment: Embodiment | None = None,
    workers: int = 1,
    backend: Backend = "local",
    address: str | None = None,
    pool: RolloutPool | None = None,
    key: str = "policy",
    progress: Callable[..., Iterable[Any]] | None = None,
    desc: str = "rollouts",
) -> list[RolloutResult]:
    """Every job's result, in the order of ``jobs``; in ``pool`` when given, else in-process
    (``workers == 1``) or in a pool made for this call. ``key`` names the policy (the method) so
    that pool workers build it once."""
    progress = progress or (lambda it, total=None, desc="": it)
    if pool is None and workers > 1 and len(jobs) > 1:
        with RolloutPool(
            min(workers, len(jobs)), embodiment_section, settings.threads, backend=backend, address=address
        ) as own:
            return run_trials(
                jobs,
                factory,
                settings,
                embodiment_section=embodiment_section,
                pool=own,
                key=key,
                progress=progress,
                desc=desc,
            )
    if pool is None:
        emb = embodiment or build_embodiment(embodiment_section)
        policy = factory(emb)
        stream: Iterator[tuple[int, RolloutResult]] = (
            (i, run_job(emb, policy, j, settings)) for i, j in enumerate(jobs)
        )
        return _collect(stream, len(jobs), progress, desc)
    return _collect(pool.imap([(i, j, key, factory, settings) for i, j in enumerate(jobs)]), len(jobs), progress, desc)


def _collect(
    stream: Iterator[tuple[int, RolloutResult]], total: int, progress: Callable[..., Iterable[Any]], desc: str
) -> list[RolloutResult]:
    out: list[RolloutResult | None] = [None] * total
    t0 = time.perf_counter()
    done = 0
    bar = progress(stream, total=total, desc=desc)
    if hasattr(bar, "unit"):  # tqdm's, and the CLI's bars and log lines: "trial 3/6"
        bar.unit = "trial"
    for i, res in bar:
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
    videos) and for the rollouts the viewer keeps (``keep_frames``); the others are dropped as results
    arrive, so memory stays small for long evaluations."""
    new = out[i]
    if new is None or new.frames is None:
        return
    key = (new.trial.task, new.trial.success)
    same = [r for r in out if r is not None and r.frames is not None and (r.trial.task, r.trial.success) == key]
    lowest = min(same, key=lambda r: r.trial.seed)
    for r in same:
        if r is not lowest and not r.keep_frames:
            r.frames = None
