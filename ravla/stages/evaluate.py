"""The ``evaluate`` stage: every method, closed loop, on the held-out tasks only.

For each held-out task the buffer holds the ``context.demos_per_task`` demonstrations that
``collect`` recorded with split ``context`` (seeds from ``SEED_BASE["context"]``); the evaluation
seeds are ``SEED_BASE["eval"] + i`` for i < ``evaluate.trials_per_task``, the same for every
method, and are checked to be disjoint from every stored episode's seed. Per method it measures
success and sub-goal rates (per task, per group, average; Wilson 95% intervals), latency per
chunk, S_ctx (table 3) and retrieval alignment accuracy (docs/evaluation.md), and keeps one success and
one failure per task for the report's videos.

Writes ``evaluation.json`` and ``videos/*.npz`` under the stage directory; ``report`` renders them.
A run stopped during a method goes on with that method when it runs again: the finished methods'
records are kept in the stage's resume directory (:class:`Kept`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import pickle
import shutil
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ravla.embodiment import SEED_BASE, Embodiment
from ravla.errors import RavlaError
from ravla.evaluate import closed_loop
from ravla.evaluate.alignment import buffer_alignment
from ravla.evaluate.latency import latency_by_k
from ravla.evaluate.metrics import EVALUATION, rates, summary_stats, weight_stats
from ravla.evaluate.policy import Policy, has_context
from ravla.evaluate.rollout import RolloutResult
from ravla.evaluate.scripted import ExpertPolicy, RandomPolicy
from ravla.evaluate.sensitivity import contextual_sensitivity
from ravla.evaluate.workers import Job, PolicyFactory, RolloutPool, RolloutSettings, run_trials
from ravla.registry import registry
from ravla.stages.context import StageContext
from ravla.store.location import Local

log = logging.getLogger(__name__)
IN_DISTRIBUTION = "in-distribution"  # the report group of tasks.in_distribution

MAX_AT_CAP = 0.05  # share of chunks with RICL's w at its cap above which the evaluation warns
MAX_SCTX_OBSERVATIONS = 250  # observations kept for S_ctx per method; each gets several random contexts


def eval_seeds(trials: int) -> list[int]:
    return [SEED_BASE["eval"] + i for i in range(trials)]


def check_context(ctx: StageContext, held: list[str], seeds: list[int]) -> tuple[dict[str, list[int]], dict[str, str]]:
    """The context episodes of each held-out task (≥ N of them), and the tasks left out for having
    fewer (``evaluate.short_context: skip``; otherwise that is an error); evaluation seeds never reused."""
    from ravla.stages.encode import context_episodes

    eps = ctx.store.episodes
    n = ctx.spec.context.demos_per_task
    out = context_episodes(ctx)  # what encode buffered: the first N of each task
    short: dict[str, str] = {}
    for task, idx in list(out.items()):
        if len(idx) >= n:
            continue
        if ctx.spec.evaluate.short_context != "skip":
            raise RavlaError(
                f"held-out task '{task}' has {len(idx)} context demonstration(s) in the store, needs {n}; "
                "run the collect stage (ravla compose ... --force collect), or set evaluate.short_context: skip",
                where="context.demos_per_task",
            )
        short[task] = f"{len(idx)} of {n} context demonstrations"
        log.warning("held-out task %s has %s: not evaluated (evaluate.short_context: skip)", task, short[task])
        del out[task]
    if len(short) == len(held):
        raise RavlaError(
            f"no held-out task has {n} context demonstrations; nothing to evaluate", where="context.demos_per_task"
        )
    used = {m.seed for m in eps.metas() if m.seed is not None and m.task in held}
    clash = sorted(used & set(seeds))
    if clash:
        raise RavlaError(
            f"evaluation seed(s) {clash[:5]} are also seeds of stored episodes of held-out tasks",
            where="evaluate.trials_per_task",
        )
    return out, short


def report_groups(ctx: StageContext, embodiment: Embodiment, held: list[str]) -> dict[str, list[str]]:
    """Groups of several tasks named in ``tasks.held_out``, and the embodiment's other groups made only
    of held-out tasks (one per set of members)."""
    groups = embodiment.groups()
    out = {g: list(groups[g]) for g in ctx.spec.tasks.held_out if g in groups and len(groups[g]) > 1}
    for g, members in groups.items():
        same = any(set(members) == set(m) for m in out.values())  # e.g. "heldout" and "paper-four"
        if g not in out and not same and len(members) > 1 and set(members) <= set(held):
            out[g] = list(members)
    return out


def method_k(method: Any) -> int:
    """Retrieved segments per chunk for the latency-vs-K plot: the grounding's ``k``, 0 for none."""
    g = method.grounding
    if g.kind == "none":
        return 0
    return int(getattr(g.options, "k", 1) or 1)


def load_method(
    store_path: str | None,
    method: str,
    embodiment: Embodiment,
    *,
    store: Any = None,
    device: str = "cpu",
    precision: str = "fp32",
    demos_per_task: int | None = None,
) -> Policy:
    """A trained method's policy, adapted to the evaluation protocol (picklable as a partial);
    ``device`` / ``precision``: the spec's (the device resolved); ``demos_per_task``: the buffer
    cut to the first n demonstrations of each task (``evaluate.context_demos``)."""
    from ravla.evaluate.adapter import adapt
    from ravla.policy.load import load_policy
    from ravla.store import open_store

    store = store if store is not None else open_store(store_path)
    return adapt(load_policy(store, method, device=device, precision=precision, demos_per_task=demos_per_task))


def run(ctx: StageContext) -> dict[str, Any]:
    spec, ev = ctx.spec, ctx.spec.evaluate
    embodiment = ctx.embodiment()
    held = ctx.evaluated_tasks()
    if not held:
        raise RavlaError(
            "no held-out tasks; evaluation runs on held-out (and tasks.in_distribution) tasks only",
            where="tasks.held_out",
        )
    seeds = eval_seeds(ev.trials_per_task)
    context, short = check_context(ctx, held, seeds)
    if ev.context_demos is not None:  # the buffer the policies load is cut the same way (load_policy)
        context = {t: sorted(idx)[: ev.context_demos] for t, idx in context.items()}
    held = [t for t in held if t not in short]
    groups = {g: [t for t in members if t in held] for g, members in report_groups(ctx, embodiment, held).items()}
    in_dist = [t for t in ctx.tasks("in_distribution") if t in held]
    if in_dist:
        groups[IN_DISTRIBUTION] = in_dist
    store_path = getattr(ctx.store, "path", None)
    entries: list[tuple[str, PolicyFactory, dict[str, Any]]] = []
    if ev.expert_reference:
        entries.append(("expert", ExpertPolicy, {"kind": "expert", "k": None}))
    if ev.random_reference:  # what chance reaches on these tasks and seeds: a reference row, no model
        entries.append(("random", RandomPolicy, {"kind": "random", "k": None, "reference": True}))
    chosen = ev.methods
    for m in spec.methods:
        if chosen is not None and m.name not in chosen:
            continue
        where: dict[str, Any] = {
            "device": str(ctx.device),
            "precision": spec.precision,
            "demos_per_task": ev.context_demos,
        }
        factory = partial(load_method, str(store_path) if store_path else None, m.name, **where)
        if store_path is None:
            factory = partial(load_method, None, m.name, store=ctx.store, **where)
        # a scheme with no head (replay) is a reference row, like the expert: not a learned method
        reference = not getattr(registry().get("grounding", m.grounding.kind), "needs_head", True)
        entries.append(
            (
                m.name,
                factory,
                {
                    "kind": "method",
                    "grounding": m.grounding.dump(),
                    "retriever": (m.retriever or spec.retriever).dump(),
                    "k": method_k(m),
                    "prior": m.resolved_prior.model_dump(),
                    "velocity_scale": m.velocity_scale,
                    "reference": reference,
                },
            )
        )
    if not entries:
        raise RavlaError("no methods to evaluate", where="methods")
    threads = _torch_threads(ev.threads)
    kept = Kept(ctx.resume_root() if ctx.main else None, device=str(ctx.device))
    try:
        out = evaluate_methods(
            entries,
            embodiment=embodiment,
            embodiment_section=spec.embodiment.dump(),
            held=held,
            seeds=seeds,
            groups=groups,
            ev=ev,
            out_dir=ctx.dir,
            progress=ctx.progress,
            seed=spec.seed,
            alignment=lambda policy: _alignment(ctx, policy, held),
            in_distribution=in_dist,
            kept=kept,
        )
    finally:
        _torch_threads(threads)
        ctx.kept_seconds += kept.seconds
    out.update(
        {
            "name": spec.name,
            "not_evaluated": short,
            "spec_hash": spec.section_hash(*_SECTIONS),
            "context": {
                "demos_per_task": ev.context_demos or spec.context.demos_per_task,
                "episodes": context,
                "seeds": {t: [ctx.store.episodes.meta(i).seed for i in idx] for t, idx in context.items()},
            },
        }
    )
    (ctx.dir / EVALUATION).write_text(json.dumps(out, indent=1, default=_json_default))
    # flat values: the CLI's stage table shows scalars; the per-method details are in evaluation.json
    summary: dict[str, Any] = {"trials_per_method": len(held) * len(seeds)}
    for name, m in out["methods"].items():
        s = m["sctx"]["mean"] if m["sctx"] and m["sctx"].get("mean") is not None else None
        summary[name] = f"{m['rates']['average']['success']['rate']:.3f}" + (
            f" (S_ctx {s:.3f})" if s is not None else ""
        )
    return summary


_SECTIONS = ("seed", "embodiment", "tasks", "context", "index", "methods", "evaluate")


def evaluate_methods(
    entries: list[tuple[str, PolicyFactory, dict[str, Any]]],
    *,
    embodiment: Embodiment,
    embodiment_section: dict[str, Any],
    held: list[str],
    seeds: list[int],
    groups: dict[str, list[str]],
    ev: Any,  # EvaluateSpec
    out_dir: Path,
    progress: Callable[..., Any] | None = None,
    seed: int = 0,
    alignment: Callable[[Policy], dict[str, Any] | None] | None = None,
    in_distribution: Sequence[str] = (),
    kept: Kept | None = None,
) -> dict[str, Any]:
    """Roll out every (name, factory, info) entry on ``held`` × ``seeds``; the evaluation record.
    Tasks in ``in_distribution`` (training tasks) are rolled out too but left out of the average.
    ``kept``: where each finished method's record goes, and those of an interrupted run come from."""
    kept = kept or Kept(None)
    tasks = embodiment.tasks()
    settings = RolloutSettings(ev.replan_every, ev.max_steps, ev.video_stride, ev.threads)
    n_trials = len(held) * len(seeds)
    video_dir = out_dir / "videos"
    video_dir.mkdir(parents=True, exist_ok=True)
    for old in video_dir.glob("*.npz"):
        old.unlink()  # frames of an earlier run must not pass for this one's
    done = {name: r for name, _, _ in entries if (r := kept.load(name, video_dir)) is not None}
    todo = [e for e in entries if e[0] not in done]
    methods: dict[str, Any] = {}
    parallel = ev.workers > 1 and n_trials > 1 and any(_picklable(f) for _, f, _ in todo)
    with contextlib.ExitStack() as stack:
        pool = (
            stack.enter_context(
                RolloutPool(
                    min(ev.workers, n_trials), embodiment_section, ev.threads, backend=ev.backend, address=ev.address
                )
            )
            if parallel
            else None
        )
        for name, factory, info in entries:
            if name in done:
                methods[name] = done[name]
                continue
            methods[name] = _evaluate_one(
                name,
                factory,
                info,
                embodiment=embodiment,
                embodiment_section=embodiment_section,
                held=held,
                seeds=seeds,
                groups=groups,
                ev=ev,
                settings=settings,
                video_dir=video_dir,
                pool=pool,
                progress=progress,
                seed=seed,
                alignment=alignment,
                average=[t for t in held if t not in set(in_distribution)] or held,
            )
            kept.save(name, methods[name], video_dir)
    return {
        "held_out": held,
        "in_distribution": list(in_distribution),
        "groups": groups,
        "seeds": {t: list(seeds) for t in held},
        "instructions": {t: tasks[t].instruction for t in held},
        "subgoals": {t: tasks[t].subgoal for t in held},
        "max_steps": {t: int(ev.max_steps or tasks[t].max_steps) for t in held},
        "replan_every": ev.replan_every,
        "trials_per_task": len(seeds),
        "workers": ev.workers,
        "sctx_samples": ev.sctx_samples,
        "methods": methods,
    }


class Kept:
    """The finished methods of an evaluate run, kept until the stage ends so that a run killed
    during one method goes on with it when compose runs again: ``<root>/methods/<method>.json``
    (the method's record, written by rename once its clips are in ``<root>/methods/videos/``).
    The root is the stage's resume directory, whose key is the stage hash and its inputs' outputs,
    so a record is only taken by the run that would have made it; the runner deletes it when the
    stage finishes. Like the training loops' checkpoints, a forced run keeps them too (delete
    ``.resume/evaluate`` to start afresh). A record made on another device (its latency would not
    compare) is not taken. ``root`` None: nothing is kept."""

    def __init__(self, root: Path | None, device: str = "cpu"):
        self.root, self.device = root, device
        self.seconds = 0.0  # what the kept methods took in the runs that made them

    def _file(self, name: str) -> Path | None:
        return None if self.root is None else self.root / "methods" / f"{name}.json"

    def load(self, name: str, video_dir: Path) -> dict[str, Any] | None:
        """The record of ``name`` from an interrupted run (its clips copied into ``video_dir``), or None."""
        f = self._file(name)
        if f is None or not f.is_file():
            return None
        try:
            saved = json.loads(f.read_text())
            record = dict(saved["record"])
            clips = [f.parent / "videos" / Path(v["file"]).name for v in _files(record)]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.warning("method %s: not keeping the record of an interrupted run (%s: %s)", name, f, exc)
            return None
        if saved.get("device") != self.device:
            log.warning(
                "method %s: not keeping the record of an interrupted run: it ran on %s, this run on %s",
                name,
                saved.get("device"),
                self.device,
            )
            return None
        missing = [c for c in clips if not c.is_file()]
        if missing:
            log.warning("method %s: not keeping the record of an interrupted run: %s is missing", name, missing[0])
            return None
        for c in clips:
            shutil.copyfile(c, video_dir / c.name)
        self.seconds += float(record.get("seconds") or 0.0)
        log.info("method %s: kept from an interrupted run of this stage (%s)", name, f)
        return record

    def save(self, name: str, record: dict[str, Any], video_dir: Path) -> None:
        f = self._file(name)
        if f is None:
            return
        (f.parent / "videos").mkdir(parents=True, exist_ok=True)
        for v in _files(record):
            shutil.copyfile(video_dir.parent / v["file"], f.parent / "videos" / Path(v["file"]).name)
        # by rename, after the clips: the record is complete or absent
        Local(f).write_bytes(json.dumps({"device": self.device, "record": record}, default=_json_default).encode())


def _evaluate_one(
    name: str,
    factory: PolicyFactory,
    info: dict[str, Any],
    *,
    embodiment: Embodiment,
    embodiment_section: dict[str, Any],
    held: list[str],
    seeds: list[int],
    groups: dict[str, list[str]],
    ev: Any,
    settings: RolloutSettings,
    video_dir: Path,
    pool: RolloutPool | None,
    progress: Callable[..., Any] | None,
    seed: int,
    alignment: Callable[[Policy], dict[str, Any] | None] | None,
    average: list[str] | None = None,
) -> dict[str, Any]:
    """One method's record: rollouts (in ``pool`` when given), rates, latency, S_ctx, alignment, videos."""
    n_trials = len(held) * len(seeds)
    t0 = time.perf_counter()
    policy = factory(embodiment)  # in this process: S_ctx, alignment, and the rollouts when workers == 1
    hooks = policy if has_context(policy) else None  # S_ctx and the latency by K act on a given context
    keep = math.ceil(min(ev.sctx_samples, MAX_SCTX_OBSERVATIONS) / n_trials) if hooks is not None else 0
    viewed = set(seeds[: ev.keep_rollouts])  # the same seeds for every method: the viewer shows them side by side
    jobs = [
        Job(t, s, record_video=ev.videos or s in viewed, keep_observations=keep, keep_frames=s in viewed)
        for t in held
        for s in seeds
    ]
    use_pool = pool
    if pool is not None and not _picklable(factory):
        log.warning(
            "method %s: its policy cannot be sent to worker processes (an in-memory store?); "
            "running its rollouts in this process",
            name,
        )
        use_pool = None

    def this_policy(_: Embodiment) -> Policy:  # the rollouts in this process reuse the policy built above
        return policy

    results = run_trials(
        jobs,
        factory if use_pool else this_policy,
        settings,
        embodiment_section=embodiment_section,
        embodiment=embodiment,
        pool=use_pool,
        key=name,
        progress=progress,
        desc=f"evaluate {name}",
    )
    trials = [r.trial for r in results]
    latencies = [x * 1000 for r in results for x in r.latencies[1:]]  # the first call of each trial warms up
    if not latencies:
        latencies = [x * 1000 for r in results for x in r.latencies]
    record: dict[str, Any] = {
        **info,
        "metadata": _metadata(policy),
        "rates": rates(trials, held, groups, average),
        "trials": [t.dump() for t in trials],
        "latency_ms": summary_stats(latencies),
        "sctx": None,
        "latency_by_k": {},
        "alignment": None,
        "retrieval_same_task": _same_task(results),
        # each chunk's top-1 retrieval over the rollouts' time, outcome and task (ravla.evaluate.closed_loop)
        "retrieval_over_time": closed_loop.summarise(
            closed_loop.Trace(r.trial.task, r.budget, r.trial.success, r.retrievals) for r in results
        ),
        # RICL's w(d) over every chunk of every rollout (mean, p10, p90, share below 0.5 and at the cap)
        "interpolation": weight_stats(
            [w for r in results for w in r.weights], (info.get("grounding") or {}).get("max_weight")
        ),
        "videos": _save_videos(name, results, video_dir) if ev.videos else [],
        # frames and per-chunk records of the first keep_rollouts seeds, for ``ravla report view``
        "rollouts": _save_rollouts(name, [r for r in results if r.keep_frames], video_dir, ev.video_stride),
    }
    w = record["interpolation"]
    if w.get("n") and w.get("at_cap", 0) > MAX_AT_CAP:
        log.warning(
            "method %s: RICL's weight sat at its cap %.2f for %.0f %% of chunks (more than %.0f %%): the "
            "blend is a fixed mix there, not w(d)",
            name,
            w["cap"],
            100 * w["at_cap"],
            100 * MAX_AT_CAP,
        )
    if hooks is not None:
        obs = [o for r in results for o in r.observations]
        log.info("method %s: S_ctx over %d samples from %d observations", name, ev.sctx_samples, len(obs))
        record["sctx"] = contextual_sensitivity(hooks, obs, ev.sctx_samples, seed=seed)
        if info.get("k"):  # a method that uses context: time it at other K too (figure 6)
            record["latency_by_k"] = latency_by_k(hooks, obs, ev.latency_ks, ev.latency_runs, seed=seed)
    if alignment is not None and info.get("kind") == "method":
        record["alignment"] = alignment(policy)
    record["seconds"] = time.perf_counter() - t0
    avg = record["rates"]["average"]["success"]
    inside = record["rates"]["groups"].get(IN_DISTRIBUTION)
    log.info(
        "method %s: success %.3f over %d trials%s (%.0f s)",
        name,
        avg["rate"],
        avg["trials"],
        f", in distribution {inside['success']['rate']:.3f} over {inside['success']['trials']}"
        if inside and set(groups.get(IN_DISTRIBUTION, ())) != set(average or held)
        else "",
        record["seconds"],
    )
    return record


def _torch_threads(n: int | None) -> int | None:
    """Set torch's intra-op threads (when torch is importable); returns the previous count."""
    try:
        import torch
    except ImportError:
        return None
    prev = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    return prev


def _picklable(obj: Any) -> bool:
    try:
        pickle.dumps(obj)
        return True
    except Exception:
        return False


def _metadata(policy: Any) -> dict[str, Any]:
    meta = getattr(policy, "metadata", None)
    try:
        return json.loads(json.dumps(meta(), default=str)) if callable(meta) else {}
    except Exception:  # metadata is informative only
        return {}


def _same_task(results: list[RolloutResult]) -> float | None:
    n = sum(r.retrieved for r in results)
    return sum(r.retrieved_same_task for r in results) / n if n else None


def _save_videos(method: str, results: list[RolloutResult], video_dir: Path) -> list[dict[str, Any]]:
    """The lowest-seed success and lowest-seed failure of each task, as npz frame stacks."""
    picked: dict[tuple[str, bool], RolloutResult] = {}
    for r in sorted(results, key=lambda r: (r.trial.task, r.trial.seed)):
        key = (r.trial.task, r.trial.success)
        if key not in picked and r.frames is not None and len(r.frames) > 1:
            picked[key] = r
    out = []
    for (task, ok), r in sorted(picked.items()):
        assert r.frames is not None, "picked only with frames"
        outcome = "success" if ok else "failure"
        path = video_dir / f"{method}__{task}__{outcome}.npz"
        np.savez_compressed(path, frames=r.frames)
        out.append(
            {
                "task": task,
                "outcome": outcome,
                "seed": r.trial.seed,
                "steps": r.trial.steps,
                "frames": int(len(r.frames)),
                "file": str(path.relative_to(video_dir.parent)),
            }
        )
    return out


def _files(record: dict[str, Any]) -> list[dict[str, Any]]:
    """The entries of a method's record that name a file under the stage directory."""
    return [*record.get("videos", []), *record.get("rollouts", [])]


def _save_rollouts(method: str, results: list[RolloutResult], video_dir: Path, stride: int) -> list[dict[str, Any]]:
    """Each rollout the viewer keeps as one npz: ``frames`` uint8 (F, H, n_cams * W, 3), every
    ``stride`` steps and the last, and ``record``, the trial with each chunk's record (JSON bytes)."""
    out: list[dict[str, Any]] = []
    for r in sorted(results, key=lambda r: (r.trial.task, r.trial.seed)):
        path = video_dir / f"rollout__{method}__{r.trial.task}__{r.trial.seed}.npz"
        record = {
            **r.trial.dump(),
            "method": method,
            "budget": r.budget,
            "subgoal_step": r.subgoal_step,
            "video_stride": stride,
            "chunks": r.chunks,
        }
        frames = r.frames if r.frames is not None else np.zeros((0, 1, 1, 3), np.uint8)
        text = json.dumps(record, default=_json_default).encode()
        np.savez_compressed(path, frames=frames, record=np.frombuffer(text, dtype=np.uint8))
        out.append(
            {
                "task": r.trial.task,
                "seed": r.trial.seed,
                "success": r.trial.success,
                "frames": int(len(frames)),
                "bytes": path.stat().st_size,
                "file": str(path.relative_to(video_dir.parent)),
            }
        )
    if out:
        log.info(
            "rollouts kept for the viewer: %s %d, %.0f kB each",
            method,
            len(out),
            sum(o["bytes"] for o in out) / len(out) / 1e3,
        )
    return out


def _alignment(ctx: StageContext, policy: Any, held: list[str]) -> dict[str, Any] | None:
    """Alignment accuracy from the keys the policy retrieves over (its buffer), on held-out context demos."""
    keyed = getattr(policy, "keyed_segments", None)
    if not callable(keyed):
        return None
    buffer = keyed()
    if buffer is None or len(buffer) == 0:
        return None
    eps = ctx.store.episodes
    wanted = {int(e) for e, t in zip(buffer.episode, buffer.task, strict=True) if str(t) in held}
    actions = {e: eps.get(e, keys=["action"]).data["action"] for e in sorted(wanted)}
    return buffer_alignment(buffer, actions, held, tolerance=ctx.spec.evaluate.alignment_tolerance)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def summary_line(summary: dict[str, Any]) -> str:
    """``6 trials per method, success: expert 100%, random 17%, ra-vla 33%, replay 50%``."""
    from ravla.stages.summary import percent

    rates = {k: float(str(v).split()[0]) for k, v in summary.items() if k != "trials_per_method"}
    n = summary["trials_per_method"]
    return f"{n} trial{'s' if n != 1 else ''} per method, success: " + ", ".join(
        f"{k} {percent(r)}" for k, r in rates.items()
    )
