"""The ``collect`` stage: fill the episode store from the spec's source.

Train tasks get the source's own count (``source.demos_per_task``); held-out tasks get
``context.demos_per_task`` episodes with split ``context`` and seeds disjoint from training and
evaluation (``SEED_BASE``). What is already stored is kept: a re-run only adds what is missing,
and a store collected with another embodiment or source is refused rather than mixed.

``collect.workers > 1`` rolls out several tasks at once in worker processes — local ``spawn``
processes, or Ray actors with ``collect.backend: ray`` (``ravla.pool``) — each building its own
embodiment and source from the spec; their episodes are appended in the serial order, task by
task, so the store is the same as with one worker. Resuming then works per task rather than per
episode.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections import Counter
from typing import Any

from ravla.data.normalize import compute_stats
from ravla.embodiment import SEED_BASE, data_version
from ravla.errors import RavlaError
from ravla.pool import WorkerPool
from ravla.registry import registry
from ravla.spec import hashed_dump
from ravla.stages.context import StageContext

log = logging.getLogger(__name__)


def _origin(ctx: StageContext) -> tuple[str, str | None]:
    """The hash of what made the episodes (embodiment options, its data version, the source kind),
    and the embodiment's data version on its own."""
    spec = ctx.spec
    version = data_version(spec.embodiment.kind)
    d: dict[str, Any] = {"embodiment": hashed_dump(spec.embodiment), "source": spec.source.kind}
    if version is not None:
        d["data_version"] = version
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16], version


def _refuse_other_origin(ctx: StageContext, origin: str, version: str | None) -> None:
    manifest = ctx.store.manifest()
    if manifest.get("episodes_origin") in (None, origin):
        return
    where = f"embodiment / source (store {getattr(ctx.store, 'path', 'memory')})"
    stored = manifest.get("episodes_data_version")
    if stored != version:
        kind = ctx.spec.embodiment.kind
        raise RavlaError(
            f"the stored episodes were made by {kind} data version {stored or 'none (older)'}, this {kind} is "
            f"data version {version or 'none'} (its experts or tasks changed); collect into another spec name, "
            "or move the store's episodes.zarr away first",
            where=where,
        )
    raise RavlaError(
        "the stored episodes were collected with another embodiment or source; use another spec "
        "name, or move the store's episodes.zarr away first",
        where=where,
    )


def run(ctx: StageContext) -> dict[str, Any]:
    spec, store = ctx.spec, ctx.store
    train, held = ctx.tasks("train"), ctx.tasks("held_out")
    leaked = sorted(set(train) & set(held))
    if leaked:
        raise RavlaError(f"held-out task(s) {', '.join(leaked)} also in the training tasks", where="tasks")
    if not train:
        raise RavlaError("no training tasks", where="tasks.train")
    outside = sorted(set(ctx.tasks("in_distribution")) - set(train))
    if outside:
        raise RavlaError(
            f"in-distribution task(s) {', '.join(outside)} are not training tasks", where="tasks.in_distribution"
        )
    held = ctx.evaluated_tasks()
    origin, version = _origin(ctx)
    eps = store.episodes
    if len(eps):
        _refuse_other_origin(ctx, origin, version)
    embodiment = ctx.embodiment()
    store.update_manifest(
        episodes_origin=origin,
        episodes_data_version=version,
        embodiment=embodiment.spec().store_record(spec.embodiment.kind),
    )
    source = registry().build("sources", spec.source, embodiment=embodiment)
    per_task = getattr(source.options, "demos_per_task", None)
    have = Counter((m.task, m.split) for m in eps.metas())
    last_seed: dict[tuple[str, str], int] = {}
    for m in eps.metas():
        if m.seed is not None:
            last_seed[(m.task, m.split)] = max(m.seed, last_seed.get((m.task, m.split), -1))
    added: Counter[tuple[str, str]] = Counter()
    plan = [("train", train, per_task), ("context", held, spec.context.demos_per_task)]
    total = sum(len(tasks) * (n or 0) for _, tasks, n in plan) or None
    jobs: list[tuple[str, str, int, int]] = []  # (task, split, missing, first seed)
    for split, tasks, n in plan:
        for task in tasks:
            missing = None if n is None else n - have[(task, split)]
            if missing is not None and missing <= 0:
                continue
            if missing is None and have[(task, split)]:
                continue  # a file source already imported this task
            jobs.append((task, split, missing or 0, last_seed.get((task, split), SEED_BASE[split] - 1) + 1))
    workers = min(spec.collect.workers, len(jobs))
    worker_stats: dict[str, Any] = {}
    if workers > 1 and per_task is not None:
        with WorkerPool(
            workers,
            _init_worker,
            (spec.embodiment.dump(), spec.source.dump()),
            backend=spec.collect.backend,
            address=spec.collect.address,
            where="collect.backend",
        ) as pool:
            results = pool.imap(_collect_task, jobs)  # in job order: appended as the serial loop would
            for (task, split, _, _), (episodes, stats) in ctx.progress(
                zip(jobs, results, strict=True), total=len(jobs), desc=f"collect ({workers} workers)"
            ):
                for ep in episodes:
                    eps.append(ep)
                    added[(task, split)] += 1
                worker_stats.update(stats)  # a task is one job: its stats come whole from one worker
    else:
        for task, split, missing, base in jobs:
            it = source.episodes([task], split=split, per_task=missing, seed_base=base)
            bar = ctx.progress(it, total=missing or None, desc=f"collect {task} ({split})")
            if hasattr(bar, "unit"):  # tqdm's, and the CLI's bars and log lines: "episode 3/8"
                bar.unit = "episode"
            for ep in bar:
                eps.append(ep)
                added[(task, split)] += 1
    train_idx = eps.select(split="train", tasks=train)
    stats = compute_stats(eps, train_idx)
    store.update_manifest(normalization=stats)
    counts = Counter((m.task, m.split) for m in eps.metas())
    return {
        "episodes": len(eps),
        "frames": int(eps.episode_ends[-1]) if len(eps) else 0,
        "added": {f"{t}/{s}": n for (t, s), n in sorted(added.items())},
        "per_task": {f"{t}/{s}": n for (t, s), n in sorted(counts.items())},
        "source_stats": worker_stats or (source.stats() if hasattr(source, "stats") else {}),
        "total_planned": total,
    }


_worker_source: Any = None


def _init_worker(embodiment: dict[str, Any], source: dict[str, Any]) -> None:
    global _worker_source
    reg = registry()
    emb = reg.build("embodiments", reg.options("embodiments", embodiment, where="embodiment"))
    _worker_source = reg.build("sources", reg.options("sources", source, where="source"), embodiment=emb)


def _collect_task(job: tuple[str, str, int, int]) -> tuple[list[Any], dict[str, Any]]:
    """One task's missing episodes, rolled out in a worker; with the source's stats for that task."""
    task, split, missing, base = job
    episodes = list(_worker_source.episodes([task], split=split, per_task=missing, seed_base=base))
    stats = _worker_source.stats() if hasattr(_worker_source, "stats") else {}
    return episodes, {task: stats[task]} if task in stats else {}


def summary_line(summary: dict[str, Any]) -> str:
    """``8 episodes, 1011 frames (8 new)``; with the demonstrations the source discarded (failed)."""
    added = sum((summary.get("added") or {}).values())
    new = f"({added} new)" if added else "(all there)"
    line = f"{summary['episodes']} episodes, {summary['frames']} frames {new}"
    stats = [s for s in (summary.get("source_stats") or {}).values() if isinstance(s, dict)]
    discarded = sum(int(s.get("discarded") or 0) for s in stats)
    return line + (f", {discarded} failed demonstration{'s' if discarded > 1 else ''} discarded" if discarded else "")
