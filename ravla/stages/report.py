"""The ``report`` stage: the evaluation rendered as the paper's tables, plots and rollout videos.

Writes under ``stores/<name>/report/``:

- ``results.json``: every number of the evaluation, the spec hash, seeds, versions, stage timings;
- ``report.md``: tables in the paper's layout (methods as rows, tasks as columns: table 2 with
  sub-goal and success per task, groups as table 1, S_ctx as table 3), trial counts and Wilson
  95% intervals, retrieval alignment, latency, the seeds;
- ``success_per_task.png``, ``latency_vs_k.png``, ``sctx_vs_success.png``, ``training.png`` (fit-policy's
  loss and adherence curves, from its manifest), ``losses.png`` (every training stage's per-step
  loss, from the CSVs under its ``logs/``);
- ``videos/<method>__<task>__<success|failure>.gif``;
- ``view/index.html``: the rollout viewer (``ravla.evaluate.viewer``; ``ravla report view`` makes it again).

Its summary carries the main table as text (``table``), which ``ravla compose`` prints last.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from typing import Any

from ravla.errors import RavlaError
from ravla.evaluate.metrics import EVALUATION
from ravla.evaluate.report import cli_command, versions, write_report
from ravla.evaluate.viewer import VIEW, write_view
from ravla.registry import registry
from ravla.stages import STAGE_NAMES
from ravla.stages.context import StageContext
from ravla.store.artifacts import read_manifest


def run(ctx: StageContext) -> dict[str, Any]:
    src = ctx.stage_dir("evaluate") / EVALUATION
    if not src.is_file():
        raise RavlaError("no evaluation to report; run the evaluate stage first", where=str(src))
    evaluation = json.loads(src.read_text())
    timings, resumed = {}, {}
    for stage in STAGE_NAMES:
        m = read_manifest(ctx.store, stage)
        if m and stage != "report":
            timings[stage] = m.get("seconds")
            if m.get("resumed_seconds"):
                resumed[stage] = m["resumed_seconds"]
    info = {
        "name": ctx.spec.name,
        "spec_hash": ctx.spec.section_hash(*[k for k in type(ctx.spec).model_fields if k != "store"]),
        "command": cli_command(),
        "generated": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "versions": versions(),
        "plugin_distributions": [d for d in registry().distributions() if d != "ravla"],
        "stage_seconds": timings,
        "resumed_seconds": resumed,
        "training": training_record(read_manifest(ctx.store, "fit-policy")),
        "training_logs": training_logs(ctx),
        "data": data_record(ctx.store),
    }
    # the rollout viewer (ravla.evaluate.viewer) over the rollouts evaluate kept; report.md links it
    view = write_view(ctx.store, ctx.dir / VIEW, evaluation=evaluation, evaluate_dir=ctx.stage_dir("evaluate"))
    info["view"] = {"index": f"{VIEW}/index.html", "rollouts": view["rollouts"], "bytes": view["bytes"]}
    return write_report(
        evaluation, ctx.dir, info=info, spec=ctx.spec.resolved(), evaluation_dir=ctx.stage_dir("evaluate")
    )


def training_record(manifest: dict[str, Any] | None) -> dict[str, Any]:
    """Per method: fit-policy's curves and last values (loss, L_rel, L_irrel, hinge share), and what
    its loss is (grounding, adherence, RICL-style interpolation: ``plots.objective``)."""
    out = {}
    for name, m in ((manifest or {}).get("summary") or {}).items():
        if isinstance(m, dict):
            out[name] = {
                k: m.get(k)
                for k in (
                    *("steps", "curve", "loss_last", "rel_last", "irrel_last", "hinge_share", "prior", "samples"),
                    *("grounding", "adherence", "hinge", "interpolation"),
                )
                if m.get(k) is not None
            }
    return out


def data_record(store: Any) -> dict[str, dict[str, Any]]:
    """Per split of the store's episodes: how many, from which sources, and how many record no
    success (an imported LeRobot dataset records none: their success is unknown, not assumed)."""
    out: dict[str, dict[str, Any]] = {}
    for m in store.episodes.metas():
        d = out.setdefault(m.split, {"episodes": 0, "sources": Counter(), "success_unknown": 0})
        d["episodes"] += 1
        d["sources"][m.source] += 1
        d["success_unknown"] += int(m.success is None)
    return {k: {**d, "sources": dict(d["sources"])} for k, d in out.items()}


def training_logs(ctx: StageContext) -> dict[str, dict[str, str]]:
    """{stage: {run: its per-step metrics CSV}} of the training stages (``ravla.train.metrics``)."""
    from ravla.train.metrics import LOGS

    out = {}
    for stage in ("pretrain", "fit-retriever", "fit-policy"):
        d = ctx.stage_dir(stage) / LOGS
        out[stage] = {p.stem: str(p) for p in sorted(d.glob("*.csv"))} if d.is_dir() else {}
    return out


def summary_line(summary: dict[str, Any]) -> str:
    """``6 methods on 1 task, 6 videos: stores/quickstart/report/report.md``."""
    m, t, v = summary["methods"], summary["tasks"], summary.get("videos", 0)
    return f"{m} methods on {t} task{'s' if t != 1 else ''}, {v} videos: {summary['report']}"
