"""Reports over several stores: the leave-one-out folds of table 2, the N / K sweep of table 4.

A leave-one-out run trains once per held-out task, so each fold's store holds one column of the
paper's table 2; :func:`merge_folds` joins the folds' ``report/results.json`` into one evaluation
(every method's trials of every fold's held-out tasks) and renders it like a single report.
:func:`sizes_table` lays out the buffer-size (N, one store per N) and retrieval-size (K, one
method per K) sweep as table 4.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ravla.errors import RavlaError
from ravla.evaluate import closed_loop
from ravla.evaluate.metrics import Trial, rates


def load_results(path: Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        for cand in (path / "report" / "results.json", path / "results.json"):
            if cand.is_file():
                path = cand
                break
    if not path.is_file():
        raise RavlaError("no results.json here (run the report stage first)", where=str(path))
    return json.loads(path.read_text())


def merge_folds(results: list[dict[str, Any]]) -> dict[str, Any]:
    """One evaluation record from folds with disjoint held-out tasks and the same method names.

    A fold's in-distribution tasks (training tasks it also rolled out) stay that fold's: they are
    keyed ``<task> [<fold>]`` (a task held out by one fold is a training task of another) and left
    out of the average, which is over the held-out tasks only."""
    if not results:
        raise RavlaError("nothing to merge")
    evs = [r["evaluation"] for r in results]
    keys = [_fold_keys(r, i) for i, r in enumerate(results)]
    held: list[str] = []
    inside: list[str] = []
    for e, key in zip(evs, keys, strict=True):
        own = [t for t in e["held_out"] if t not in key]  # key: this fold's in-distribution tasks
        dup = [t for t in own if t in held]
        if dup:
            raise RavlaError(f"task(s) {', '.join(dup)} held out in more than one fold")
        held += own
        inside += [key[t] for t in e["held_out"] if t in key]
    names = list(evs[0]["methods"])
    for r, e in zip(results, evs, strict=True):
        missing = [n for n in names if n not in e["methods"]]
        if missing:
            raise RavlaError(f"fold '{r.get('name')}' lacks method(s) {', '.join(missing)}")
    groups: dict[str, list[str]] = {}
    for e, key in zip(evs, keys, strict=True):
        for g, members in (e.get("groups") or {}).items():
            mine = groups.setdefault(g, [])
            mine += [key.get(t, t) for t in members if key.get(t, t) not in mine]
    tasks = held + inside
    methods: dict[str, Any] = {}
    for name in names:
        parts = [e["methods"][name] for e in evs]
        trials = [
            Trial(**{**t, "task": key.get(t["task"], t["task"])})
            for p, key in zip(parts, keys, strict=True)
            for t in p["trials"]
        ]
        first = parts[0]
        methods[name] = {
            **{k: first.get(k) for k in ("kind", "grounding", "retriever", "k", "metadata", "prior", "velocity_scale")},
            "reference": bool(first.get("reference")),  # replay: a reference row, not a learned method
            "rates": rates(trials, tasks, groups, average=held),
            "trials": [t.dump() for t in trials],
            "latency_ms": _merge_stats([p["latency_ms"] for p in parts]),
            "sctx": _merge_stats([p["sctx"] for p in parts if p.get("sctx")]) or None,
            "latency_by_k": {
                k: _merge_stats([(p.get("latency_by_k") or {}).get(k) for p in parts])
                for k in sorted({k for p in parts for k in (p.get("latency_by_k") or {})}, key=int)
            },
            "interpolation": _merge_weights([p.get("interpolation") for p in parts]),
            "alignment": _merge_alignment([p["alignment"] for p in parts if p.get("alignment")]),
            "retrieval_same_task": _mean([p.get("retrieval_same_task") for p in parts]),
            "retrieval_over_time": closed_loop.merge([p.get("retrieval_over_time") for p in parts], keys),
            "videos": [{**v, "fold": i} for i, p in enumerate(parts) for v in p.get("videos", [])],
            "seconds": sum(p.get("seconds") or 0 for p in parts),
        }
    merged = {
        k: {key.get(t, t): v for e, key in zip(evs, keys, strict=True) for t, v in (e.get(k) or {}).items()}
        for k in ("seeds", "instructions", "subgoals", "max_steps")
    }
    return {
        "held_out": tasks,
        "in_distribution": inside,
        "groups": groups,
        **merged,
        "replan_every": evs[0]["replan_every"],
        "trials_per_task": evs[0]["trials_per_task"],
        "workers": evs[0].get("workers"),
        "sctx_samples": evs[0].get("sctx_samples"),
        "methods": methods,
        "folds": [r.get("name") for r in results],
        "context": {
            "demos_per_task": (evs[0].get("context") or {}).get("demos_per_task"),
            "seeds": {t: s for e in evs for t, s in ((e.get("context") or {}).get("seeds") or {}).items()},
        },
    }


def _fold_keys(result: dict[str, Any], index: int) -> dict[str, str]:
    """A fold's in-distribution task → its key in the merged record (``<task> [<fold>]``)."""
    fold = result.get("name") or f"fold {index + 1}"
    return {t: f"{t} [{fold}]" for t in result["evaluation"].get("in_distribution") or []}


def _merge_stats(parts: Sequence[dict[str, Any] | None]) -> dict[str, Any]:
    """Count-weighted mean and median (approximate for the median), outer p10 / p90; a part without
    the statistic (None) or with n = 0 is left out."""
    stats = [s for s in parts if s and s.get("n")]
    if not stats:
        return {"n": 0}
    n = sum(s["n"] for s in stats)
    out: dict[str, Any] = {"n": n}
    for k in ("mean", "median"):
        if all(s.get(k) is not None for s in stats):
            out[k] = sum(s[k] * s["n"] for s in stats) / n
    for k, pick in (("p10", min), ("p90", max), ("min", min), ("max", max)):
        vals = [s[k] for s in stats if s.get(k) is not None]
        if vals:
            out[k] = pick(vals)
    return out


def _merge_weights(stats: list[dict[str, Any] | None]) -> dict[str, Any]:
    """RICL's w over the folds' chunks: as :func:`_merge_stats`, with the shares below 0.5 and at the
    cap weighted by each fold's count."""
    kept: list[dict[str, Any]] = [s for s in stats if s and s.get("n")]
    out = _merge_stats(kept)
    if kept:
        for k in ("below_half", "at_cap"):
            out[k] = sum((s.get(k) or 0.0) * s["n"] for s in kept) / out["n"]
        out["cap"] = kept[0].get("cap")
    return out


def _merge_alignment(parts: list[dict[str, Any]]) -> dict[str, Any] | None:
    parts = [p for p in parts if p.get("segments")]
    if not parts:
        return None
    ok, n = sum(p["aligned"] for p in parts), sum(p["segments"] for p in parts)
    chance = sum((p.get("chance") or 0) * p["segments"] for p in parts) / n
    return {
        "accuracy": ok / n,
        "chance": chance,
        "aligned": ok,
        "segments": n,
        "tasks": {t: v for p in parts for t, v in p.get("tasks", {}).items()},
        "tolerance_strides": parts[0].get("tolerance_strides"),
    }


def _mean(xs: list[float | None]) -> float | None:
    vals = [x for x in xs if x is not None]
    return sum(vals) / len(vals) if vals else None


def write_merged(paths: list[Path], out_dir: Path, *, name: str) -> dict[str, Any]:
    """Merge folds' results and write a report (results.json, report.md, plots; the folds' GIFs under
    ``videos/<fold name>/``)."""
    from ravla.evaluate.report import cli_command, unlinked, versions, write_report

    results = [load_results(p) for p in paths]
    evaluation = merge_folds(results)
    info = {
        "name": name,
        "spec_hash": [r.get("spec_hash") for r in results],
        "versions": versions(),
        "generated": results[-1].get("generated"),
        "command": cli_command(),
        "fold_commands": [r.get("command") for r in results],
        "stage_seconds": {
            f"{r.get('name')}": sum(v for v in (r.get("stage_seconds") or {}).values() if v) for r in results
        },
    }
    summary = write_report(evaluation, Path(out_dir), info=info)
    for i, (p, r) in enumerate(zip(paths, results, strict=True)):
        src = _report_dir(Path(p)) / "videos"
        if src.is_dir():  # one folder per fold: two folds' GIFs of the same task and method differ
            dst = Path(out_dir) / "videos" / str(r.get("name") or f"fold-{i}")
            dst.mkdir(parents=True, exist_ok=True)
            for gif in src.glob("*.gif"):
                shutil.copy2(gif, unlinked(dst / gif.name))  # a new inode: a hard-linked copy keeps its GIF
    return summary


def _report_dir(p: Path) -> Path:
    if p.is_file():
        return p.parent
    return p / "report" if (p / "report").is_dir() else p


def sizes_table(results: list[dict[str, Any]], method_prefix: str = "ra-vla") -> str:
    """Table 4: average success vs buffer size N (one result per N) and retrieval size K (methods)."""
    by_n: dict[int, float] = {}
    by_k: dict[int, float] = {}
    for r in results:
        e = r["evaluation"]
        n = (e.get("context") or {}).get("demos_per_task")
        for name, m in e["methods"].items():
            if not name.startswith(method_prefix) or m.get("k") is None:
                continue
            rate = m["rates"]["average"]["success"]["rate"]
            if m["k"] == 1 and n is not None:
                by_n[int(n)] = rate
            by_k.setdefault(int(m["k"]), rate)
    cols = sorted(set(by_n) | set(by_k))
    if not cols:
        raise RavlaError(f"no method named {method_prefix}* with a K in these results")
    head = "| | " + " | ".join(str(c) for c in cols) + " |"
    sep = "| --- | " + " | ".join("---:" for _ in cols) + " |"
    row = lambda label, d: f"| {label} | " + " | ".join(f"{d[c]:.3f}" if c in d else "–" for c in cols) + " |"  # noqa: E731
    return "\n".join([head, sep, row("N", by_n), row("K", by_k)])
