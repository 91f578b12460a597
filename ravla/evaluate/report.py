"""The report's rendering: the evaluation as the paper's tables, plots and rollout videos.

``write_report`` writes ``results.json``, ``report.md``, the plots and the videos into a directory;
the ``report`` stage (``ravla.stages.report``) calls it on the store's evaluation, and
``ravla evaluate merge`` (``ravla.evaluate.merge``) on folds merged into one.
"""

from __future__ import annotations

import json
import logging
import platform
import shlex
import sys
from importlib import metadata as md
from pathlib import Path
from typing import Any

import numpy as np

from ravla.errors import RavlaError
from ravla.evaluate import plots
from ravla.evaluate.video import write_gif
from ravla.registry import registry
from ravla.store.location import Local

log = logging.getLogger(__name__)

# the libraries whose versions a report records; the plugin distributions come from the registry
DISTRIBUTIONS = (
    "ravla",
    "torch",
    "numpy",
    "mujoco",
    "mink",
    "zarr",
    "faiss-cpu",
    "transformers",
    "dtaidistance",
    "matplotlib",
    "imageio",
    "pillow",
)


def cli_command() -> str | None:
    """The ``ravla ...`` command line that is running, when it is the CLI (``ravla``, ``-m ravla`` or
    ``-m ravla.cli``)."""
    argv0 = Path(sys.argv[0])
    if argv0.name in ("ravla", "cli.py") or (argv0.name == "__main__.py" and argv0.parent.name == "ravla"):
        return shlex.join(["ravla", *sys.argv[1:]])  # quoted: the line can be pasted into a shell
    return None


def versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    plugins = [d for d in registry().distributions() if d not in DISTRIBUTIONS]
    for dist in (*DISTRIBUTIONS, *plugins):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    commit = _git_commit()
    if commit:
        out["ravla_git"] = commit
    return out


def _git_commit() -> str | None:
    """The checkout's commit (``+dirty`` with uncommitted changes) when ravla runs from a git checkout."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (rev + ("+dirty" if dirty else "")) if rev else None


def write_report(
    evaluation: dict[str, Any],
    out_dir: Path,
    *,
    info: dict[str, Any],
    spec: dict[str, Any] | None = None,
    evaluation_dir: Path | None = None,
) -> dict[str, Any]:
    """Render ``evaluation`` (as the evaluate stage wrote it) into ``out_dir``; the stage summary.

    Every file is written anew, never into the file already there: a copy of the store made with
    hard links (``cp -al``) keeps its own report (text by temporary file + rename, figures and
    GIFs after unlinking the old name)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    short = short_successes(evaluation)  # successes in under half the expert's steps on the same seed
    results = {**info, "spec": spec, "evaluation": evaluation, "short_successes": short}
    replace_text(out_dir / "results.json", json.dumps(results, indent=1))
    training = info.get("training") or {}
    logs = {s: {n: Path(p) for n, p in runs.items()} for s, runs in (info.get("training_logs") or {}).items()}
    colors = plots.report_colors(evaluation, training, logs)  # one colour per method in every figure
    figures = {
        "success_per_task": plots.success_per_task(evaluation, unlinked(out_dir / "success_per_task.png"), colors),
        "latency_vs_k": plots.latency_vs_k(evaluation, unlinked(out_dir / "latency_vs_k.png"), colors),
        "sctx_vs_success": plots.sctx_vs_success(evaluation, unlinked(out_dir / "sctx_vs_success.png"), colors),
        "training": plots.training_curves(training, unlinked(out_dir / "training.png"), colors),
        "losses": plots.training_steps(logs, unlinked(out_dir / "losses.png"), colors),
    }
    videos = []
    for old in (out_dir / "videos").glob("*.gif"):
        old.unlink()  # a re-run's videos replace the last run's, none left over
    if evaluation_dir is not None:
        for name, m in evaluation["methods"].items():
            for v in m.get("videos", []):
                src = evaluation_dir / v["file"]
                if not src.is_file():
                    log.warning("video frames %s missing; skipped", src)
                    continue
                gif = out_dir / "videos" / (Path(v["file"]).stem + ".gif")
                write_gif(np.load(src)["frames"], gif, success=v["outcome"] == "success")
                videos.append({**v, "method": name, "gif": str(gif.relative_to(out_dir))})
    short = [dict(x) for x in short]
    if evaluation_dir is not None:
        for old in (out_dir / "short").glob("*.png"):
            old.unlink()
        for x in short:
            x["strip"] = _short_strip(evaluation, x, evaluation_dir, out_dir)
    main = main_table(evaluation)
    md_text = render_markdown(evaluation, info, figures, videos, main, short)
    replace_text(out_dir / "report.md", md_text)
    return {
        "methods": len(evaluation["methods"]),
        "tasks": len(evaluation["held_out"]),
        "videos": len(videos),
        "report": str(out_dir / "report.md"),
        "table": main,
        "results": main_results(evaluation),  # the same numbers, for ravla compose's terminal table
    }


def replace_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` by temporary file + rename (a new inode); a one-line error naming
    the path when it cannot be written."""
    try:
        Local(path).write_bytes(text.encode())
    except OSError as exc:
        raise RavlaError(f"cannot write ({exc.strerror or exc})", where=str(path)) from None


def unlinked(path: Path) -> Path:
    """``path`` with whatever file was there removed, so that a writer creates a new inode."""
    path.unlink(missing_ok=True)
    return path


# -- successes much shorter than the expert's -----------------------------------------------------------

SHORT = 0.5  # a success in fewer than this share of the expert's steps on the same seed is flagged
STRIP_FRAMES = 8  # frames in a flagged success's strip


def short_successes(evaluation: dict[str, Any]) -> list[dict[str, Any]]:
    """Each success of a method other than the expert that took fewer than ``SHORT`` of the expert's
    steps on the same task and seed (the expert row has to be there): a task reached by a shortcut,
    or by chance, rather than by doing it. Sorted by method, task and seed."""
    expert = next((m for m in evaluation["methods"].values() if m.get("kind") == "expert"), None)
    if expert is None:
        return []
    steps = {(t["task"], t["seed"]): t["steps"] for t in expert.get("trials", []) if t["success"]}
    out = []
    for name, m in evaluation["methods"].items():
        if m.get("kind") == "expert":
            continue
        for t in m.get("trials", []):
            e = steps.get((t["task"], t["seed"]))
            if t["success"] and e and t["steps"] < SHORT * e:
                out.append({"method": name, "task": t["task"], "seed": t["seed"], "steps": t["steps"], "expert": e})
    return sorted(out, key=lambda x: (x["method"], x["task"], x["seed"]))


def _frames_of(m: dict[str, Any], task: str, seed: int, evaluation_dir: Path) -> np.ndarray | None:
    """The frames evaluate kept of ``m``'s trial (task, seed): its success video or a kept rollout."""
    kept = [v for v in m.get("videos", []) if v.get("outcome") == "success"] + list(m.get("rollouts", []))
    for v in kept:
        f = evaluation_dir / v["file"]
        if v.get("task") == task and v.get("seed") == seed and f.is_file():
            frames = np.load(f)["frames"]
            if len(frames) > 1:
                return frames
    return None


def _short_strip(evaluation: dict[str, Any], x: dict[str, Any], evaluation_dir: Path, out_dir: Path) -> str | None:
    """A PNG of ``STRIP_FRAMES`` frames of the flagged success, first to last, side by side (each
    upscaled like the videos); its path relative to ``out_dir``, None when no frames were kept."""
    import imageio.v3 as iio

    from ravla.evaluate.video import MIN_HEIGHT

    frames = _frames_of(evaluation["methods"][x["method"]], x["task"], x["seed"], evaluation_dir)
    if frames is None:
        return None
    pick = np.unique(np.linspace(0, len(frames) - 1, STRIP_FRAMES).round().astype(int))
    strip = np.concatenate([frames[i] for i in pick], axis=1)  # (H, n * W', 3): time runs left to right
    scale = max(1, -(-MIN_HEIGHT // strip.shape[0]))
    strip = strip.repeat(scale, axis=0).repeat(scale, axis=1)
    path = out_dir / "short" / f"{x['method']}__{x['task']}__{x['seed']}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(unlinked(path), strip)
    return str(path.relative_to(out_dir))


def short_section(short: list[dict[str, Any]]) -> list[str]:
    if not short:
        return []
    lines = [
        "",
        "## Successes in under half the expert's steps",
        "",
        f"A success in fewer than {SHORT:.0%} of the steps the expert took on the same task and seed: a "
        "shortcut or a lucky bump rather than the task done, unless the frames show otherwise (frames "
        "first to last, left to right; both cameras side by side).",
        "",
        _md(
            ["Method", "Task", "Seed", "Steps", "Expert's steps", "Frames"],
            [
                [
                    x["method"],
                    x["task"],
                    str(x["seed"]),
                    str(x["steps"]),
                    str(x["expert"]),
                    f"[strip]({x['strip']})" if x.get("strip") else "not kept",
                ]
                for x in short
            ],
            ["l", "l", "r", "r", "r", "l"],
        ),
    ]
    for x in short:
        if x.get("strip"):
            lines += ["", f"{x['method']} · {x['task']} · seed {x['seed']} ({x['steps']} steps, expert {x['expert']}):"]
            lines += ["", f"![{x['method']} {x['task']} {x['seed']}]({x['strip']})"]
    return lines


# -- tables -----------------------------------------------------------------------------------------


def _task_sets(evaluation: dict[str, Any]) -> str:
    """ "Held-out tasks: …." and, where there are any, the in-distribution (training) tasks."""
    inside = evaluation.get("in_distribution") or []
    held = [t for t in evaluation["held_out"] if t not in inside]
    text = f"Held-out tasks: {', '.join(held) or 'none'}."
    if inside:
        text += (
            f" In distribution (training tasks, with context demonstrations never trained on; "
            f"outside the average): {', '.join(inside)}."
        )
    return text


def _f(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _md(header: list[str], rows: list[list[str]], align: list[str] | None = None) -> str:
    align = align or ["l"] + ["r"] * (len(header) - 1)
    sep = ["---" if a == "l" else "---:" for a in align]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(sep) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def main_table(evaluation: dict[str, Any]) -> str:
    """Paper table 2's layout: per task its sub-goal rate (italic) and success rate, then the average."""
    tasks = evaluation["held_out"]
    subgoals = evaluation.get("subgoals", {})
    in_dist = set(evaluation.get("in_distribution", []))
    header = ["Method"]
    for t in tasks:
        label = f"{t} (in distribution)" if t in in_dist else t
        if subgoals.get(t):
            header.append(f"{label}: *{subgoals[t]}*")
        header.append(f"{label}: success")
    header.append("Average (held-out)" if in_dist and len(in_dist) < len(tasks) else "Average")
    best = _best(evaluation)
    rows = []
    for name, m in evaluation["methods"].items():
        r = m["rates"]
        learned = _learned(m)  # a reference tying the best is not bold
        row = [name]
        for t in tasks:
            if subgoals.get(t):
                row.append(_f(r["tasks"][t]["subgoal"]["rate"]))
            row.append(_mark(r["tasks"][t]["success"]["rate"], best.get(t) if learned else None))
        row.append(_mark(r["average"]["success"]["rate"], best.get("__average__") if learned else None, digits=4))
        rows.append(row)
    return _md(header, rows)


def main_results(evaluation: dict[str, Any]) -> dict[str, Any]:
    """The main table's numbers, for a front end that draws its own (``ravla compose``'s terminal
    table): its title (held-out tasks, or in distribution where every task is a training task), its
    columns, per method whether it is a reference (``expert``, ``random``, ``replay``, or another
    reference row's grounding kind) and per cell successes / trials and whether it is the best
    learned one. ``verdict``: ``beats-random`` (one is marked, above the random row) or ``best``
    (marked, no random row); else why none is: ``not-above-random``, ``none-succeeded`` (no random
    row and no learned success) or ``too-few`` (under two learned methods)."""
    tasks = evaluation["held_out"]
    subgoals = evaluation.get("subgoals", {})
    in_dist = set(evaluation.get("in_distribution", []))
    columns = []
    for t in tasks:
        label = f"{t} (in distribution)" if t in in_dist else t
        if subgoals.get(t):
            columns.append({"task": t, "what": "subgoal", "label": f"{label}: {subgoals[t]}"})
        columns.append({"task": t, "what": "success", "label": f"{label}: success"})
    best = _best(evaluation)

    def cell(c: dict[str, Any], mark: float | None) -> dict[str, Any]:
        return {
            "rate": c["rate"],
            "successes": c.get("successes"),
            "trials": c.get("trials"),
            "best": mark is not None and abs(c["rate"] - mark) < 1e-12,
        }

    rows = []
    for name, m in evaluation["methods"].items():
        r, learned = m["rates"], _learned(m)
        cells = [
            cell(
                r["tasks"][c["task"]][c["what"]],
                best.get(c["task"]) if learned and c["what"] == "success" else None,
            )
            for c in columns
        ]
        rows.append(
            {
                "method": name,
                "reference": None if learned else _reference(m),
                "cells": cells,
                "average": cell(r["average"]["success"], best.get("__average__") if learned else None),
            }
        )
    learned_avg = [row["average"]["rate"] for row in rows if row["reference"] is None]
    random = _random_rates(evaluation)
    if len(learned_avg) < 2:
        verdict = "too-few"
    elif "__average__" in best:
        verdict = "beats-random" if random else "best"
    elif random:
        verdict = "not-above-random"
    else:
        verdict = "none-succeeded"
    only_in_dist = bool(tasks) and set(tasks) <= in_dist  # a sizing run: no held-out task at all
    return {
        "title": "success in distribution (training tasks)" if only_in_dist else "success on held-out tasks",
        "columns": columns,
        "average": "Average (held-out)" if in_dist and len(in_dist) < len(tasks) else "Average",
        "rows": rows,
        "verdict": verdict,
        "random": random.get("__average__"),
        "trials_per_task": evaluation.get("trials_per_task"),
    }


def _best(evaluation: dict[str, Any]) -> dict[str, float]:
    """Per task (and ``__average__``) the best learned method's success rate, where it is above
    zero and above the random row's (a method at chance is not marked best)."""
    out: dict[str, float] = {}
    learned = {n: m for n, m in evaluation["methods"].items() if _learned(m)}
    if len(learned) < 2:
        return out
    for t in evaluation["held_out"]:
        out[t] = max(m["rates"]["tasks"][t]["success"]["rate"] for m in learned.values())
    out["__average__"] = max(m["rates"]["average"]["success"]["rate"] for m in learned.values())
    random = _random_rates(evaluation)
    return {k: v for k, v in out.items() if v > 0 and v > random.get(k, -1.0) + 1e-12}


def _random_rates(evaluation: dict[str, Any]) -> dict[str, float]:
    """The random reference row's success rate per task and ``__average__`` ({} without one)."""
    for m in evaluation["methods"].values():
        if m.get("kind") == "random":
            r = m["rates"]
            return {
                **{t: r["tasks"][t]["success"]["rate"] for t in evaluation["held_out"]},
                "__average__": r["average"]["success"]["rate"],
            }
    return {}


def _reference(m: dict[str, Any]) -> str:
    """What a reference row is: ``expert``, ``random``, or its grounding kind (``replay``)."""
    if m.get("kind") in ("expert", "random"):
        return str(m["kind"])
    return str((m.get("grounding") or {}).get("kind") or "reference")


def _learned(m: dict[str, Any]) -> bool:
    """A method the table ranks: not the expert, not a reference row (replay)."""
    return m.get("kind") != "expert" and not m.get("reference")


def _mark(x: float, best: float | None, digits: int = 3) -> str:
    s = _f(x, digits)
    return f"**{s}**" if best is not None and best > 0 and abs(x - best) < 1e-12 else s


def ci_table(evaluation: dict[str, Any]) -> str:
    tasks = evaluation["held_out"]
    header = ["Method", *tasks, "Average"]
    rows = []
    for name, m in evaluation["methods"].items():
        r = m["rates"]
        cells = [r["tasks"][t]["success"] for t in tasks] + [r["average"]["success"]]
        rows.append(
            [name] + [f"{c['successes']}/{c['trials']} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]" for c in cells]
        )
    return _md(header, rows)


def group_table(evaluation: dict[str, Any]) -> str | None:
    groups = list(evaluation.get("groups") or {})
    if not groups:
        return None
    header = ["Retriever", "Method", *groups, "Average"]
    rows = []
    for name, m in evaluation["methods"].items():
        r = m["rates"]
        retriever = (m.get("retriever") or {}).get("kind", "–") if m.get("k") else "–"
        cells = [_f(r["groups"][g]["success"]["rate"]) if g in r["groups"] else "–" for g in groups]
        rows.append([retriever, name, *cells, _f(r["average"]["success"]["rate"], 4)])
    return _md(header, rows, ["l", "l"] + ["r"] * (len(groups) + 1))


def sctx_table(evaluation: dict[str, Any]) -> str:
    rows = []
    for name, m in evaluation["methods"].items():
        s = m.get("sctx") or {}
        rows.append(
            [
                name,
                _f(s.get("mean"), 4),
                _f(s.get("median"), 4),
                str(s.get("n", "–")),
                _f(m["rates"]["average"]["success"]["rate"]),
            ]
        )
    return _md(["Method", "S_ctx (mean)", "median", "samples", "Average success"], rows)


def interpolation_table(evaluation: dict[str, Any]) -> str | None:
    rows = []
    for name, m in evaluation["methods"].items():
        w = m.get("interpolation") or {}
        if w.get("n"):
            rows.append(
                [
                    name,
                    _f(w.get("mean")),
                    _f(w.get("p10")),
                    _f(w.get("p90")),
                    _f(w.get("below_half")),
                    _f(w.get("cap"), 2),
                    _f(w.get("at_cap")),
                    str(w["n"]),
                ]
            )
    if not rows:
        return None
    return _md(["Method", "w mean", "p10", "p90", "share w < 0.5", "cap", "share at cap", "chunks"], rows)


def training_table(training: dict[str, Any]) -> str | None:
    rows = []
    for name, t in training.items():
        if t.get("steps"):
            rows.append(
                [
                    name,
                    plots.objective(t),
                    str(t["steps"]),
                    _f(t.get("loss_last"), 4),
                    _f(t.get("rel_last"), 4),
                    _f(t.get("irrel_last"), 4),
                    _hinge_share(t),
                ]
            )
    if not rows:
        return None
    return _md(
        ["Method", "objective", "steps", "loss (last 10 %)", "L_rel", "L_irrel", "hinge active (all steps)"], rows
    )


def _hinge_share(t: dict[str, Any]) -> str:
    """The hinge's active share over every step, with its unit: the share of steps for the batch
    hinge (one hinge per step), the mean share of samples per step for the per-sample hinge."""
    share = t.get("hinge_share")
    if share is None:
        return "–"
    return f"{_f(share)} of {'samples' if t.get('hinge') == 'sample' else 'steps'}"


def retrieval_table(evaluation: dict[str, Any]) -> str:
    rows = []
    for name, m in evaluation["methods"].items():
        a = m.get("alignment") or {}
        same = m.get("retrieval_same_task")
        retriever = (m.get("retriever") or {}).get("kind", "–")
        rows.append(
            [
                name,
                retriever if m.get("k") else "–",
                _f(a.get("accuracy")),
                _f(a.get("chance")),
                str(a.get("segments", "–")),
                _f(same),
            ]
        )
    return _md(
        ["Method", "Retriever", "Alignment accuracy (±1 stride)", "chance", "segments", "retrieved from the same task"],
        rows,
        ["l", "l", "r", "r", "r", "r"],
    )


def closed_loop_table(evaluation: dict[str, Any]) -> str | None:
    """Each chunk's top-1 retrieval in the rollouts, by fifth of the step budget (closed_loop)."""
    rows = []
    for name, m in evaluation["methods"].items():
        t = m.get("retrieval_over_time")
        if not t:
            continue
        cells = [
            f"{_f(b.get('same_task'), 2)} ({_f(b.get('abs_lag'), 0)})" if b.get("chunks") else "–"
            for b in t["by_fifth"]
        ]
        out = t.get("by_outcome") or {}
        rows.append(
            [
                name,
                _f(t.get("first_chunk_same_task"), 2),
                *cells,
                _f((out.get("success") or {}).get("same_task"), 2),
                _f((out.get("failure") or {}).get("same_task"), 2),
                str(t["chunks"]),
            ]
        )
    if not rows:
        return None
    fifths = [f"{i}/5" for i in range(1, 6)]
    return _md(["Method", "first chunk", *fifths, "successes", "failures", "chunks"], rows)


def deviation_table(evaluation: dict[str, Any]) -> str | None:
    """How far each executed chunk is from the top-1 retrieved chunk, by fifth of the step budget."""
    rows = []
    for name, m in evaluation["methods"].items():
        t = m.get("retrieval_over_time")
        if not t or not t.get("deviated"):
            continue
        out = t.get("by_outcome") or {}
        rows.append(
            [
                name,
                _f(t.get("deviation"), 3),
                *[_f(b.get("deviation"), 3) if b.get("deviated") else "–" for b in t["by_fifth"]],
                _f((out.get("success") or {}).get("deviation"), 3),
                _f((out.get("failure") or {}).get("deviation"), 3),
                str(t["deviated"]),
            ]
        )
    if not rows:
        return None
    fifths = [f"{i}/5" for i in range(1, 6)]
    return _md(["Method", "all", *fifths, "successes", "failures", "chunks"], rows)


def latency_table(evaluation: dict[str, Any]) -> str:
    rows = []
    for name, m in evaluation["methods"].items():
        lat = m["latency_ms"]
        rows.append(
            [
                name,
                "–" if m.get("k") is None else str(m["k"]),
                _f(lat.get("median"), 2),
                _f(lat.get("p10"), 2),
                _f(lat.get("p90"), 2),
                str(lat.get("n", 0)),
            ]
        )
    return _md(["Method", "K", "median ms", "p10", "p90", "chunks"], rows)


def latency_k_table(evaluation: dict[str, Any]) -> str | None:
    curves = {n: m["latency_by_k"] for n, m in evaluation["methods"].items() if m.get("latency_by_k")}
    if not curves:
        return None
    ks = sorted({int(k) for c in curves.values() for k in c})
    rows = []
    for name, c in curves.items():
        cells = []
        for k in ks:
            v = c.get(str(k)) or {}
            cells.append(_f(v.get("median"), 1) if v.get("n") else ("refused" if v.get("error") else "–"))
        rows.append([name, *cells])
    return _md(["Method", *[f"K={k} ms" for k in ks]], rows)


_SPLIT_WORDS = {"train": "training episodes", "context": "context demonstrations", "eval": "evaluation episodes"}


def data_line(data: dict[str, Any]) -> str | None:
    """``Data: 240 training episodes (scripted), 16 context demonstrations (lerobot; success unknown
    for 16: their dataset records none).``; None without a record (a merged report)."""
    parts = []
    for split, words in _SPLIT_WORDS.items():
        d = data.get(split)
        if not d:
            continue
        notes = [", ".join(sorted(d.get("sources") or {}))]
        if d.get("success_unknown"):
            notes.append(f"success unknown for {d['success_unknown']}: their dataset records none")
        parts.append(f"{d['episodes']} {words} ({'; '.join(n for n in notes if n)})")
    return f"Data: {', '.join(parts)}." if parts else None


def render_markdown(
    evaluation: dict[str, Any],
    info: dict[str, Any],
    figures: dict[str, Path | None],  # None: a figure with nothing to draw
    videos: list[dict[str, Any]],
    main: str,
    short: list[dict[str, Any]] | None = None,
) -> str:
    tasks = evaluation["held_out"]
    v = info.get("versions", {})
    total = sum(s for s in (info.get("stage_seconds") or {}).values() if s)
    head = []
    if info.get("generated"):
        head.append(f"Generated {info['generated']}.")
    if isinstance(info.get("spec_hash"), str):
        head.append(f"Spec hash `{info['spec_hash'][:16]}`.")
    if v:
        shown = ("ravla", "ravla_git", *info.get("plugin_distributions", ()), "torch", "mujoco", "python")
        head.append(", ".join(f"{d} {v[d]}" for d in shown if d in v) + ".")
    parts = [f"# ravla report: {info.get('name')}", "", " ".join(head)]
    if info.get("fold_commands"):
        parts += ["", "Folds:", ""] + [f"- `{c}`" for c in info["fold_commands"] if c]
    if info.get("command"):
        parts += ["", f"Command: `{info['command']}`"]
    if total:
        earlier = info.get("resumed_seconds") or {}
        stages = ", ".join(
            f"{k} {s:.0f} s" + (f" ({earlier[k]:.0f} s of it before a resume)" if earlier.get(k) else "")
            for k, s in info["stage_seconds"].items()
            if s is not None
        )
        parts += ["", f"Wall time of the stages: {total:.0f} s ({stages})."]
    parts += [
        "",
        f"{_task_sets(evaluation)} {evaluation['trials_per_task']} trials per task and method, "
        f"re-planning every {evaluation['replan_every']} steps of each chunk, step budget "
        + ", ".join(f"{t} {n}" for t, n in evaluation["max_steps"].items())
        + "."
        + "".join(f" Not evaluated: {t} ({why})." for t, why in (evaluation.get("not_evaluated") or {}).items()),
    ]
    data = data_line(info.get("data") or {})
    if data:
        parts += ["", data]
    parts += [
        "",
        "## Success on held-out tasks (paper table 2 layout)",
        "",
        "Sub-goal rate (italic column names) and success rate per task; Average is the mean of the "
        "per-task success rates. Bold: best learned method, where it is above random (the expert, replay, "
        "which executes the retrieved chunk as it is, and random, uniformly random actions in the action "
        "space, are references: a learned method at the random row's level has learned nothing the table "
        "can show).",
        "",
        main,
        "",
        "### Trials and Wilson 95% intervals",
        "",
        ci_table(evaluation),
        *short_section(short or []),
    ]
    g = group_table(evaluation)
    if g:
        parts += ["", "## Per task group (paper table 1 layout)", "", g]
    parts += [
        "",
        "## Contextual sensitivity (paper table 3)",
        "",
        f"S_ctx = ‖π(D_ret) − π(D_rand)‖ / ‖π(D_ret)‖ with the same denoising noise, over "
        f"{evaluation.get('sctx_samples')} samples (observations from the rollouts, random context "
        "drawn from the whole buffer). – : the policy exposes no context.",
        "",
        sctx_table(evaluation),
        "",
    ]
    wt = interpolation_table(evaluation)
    if wt:
        parts += [
            "",
            "### RICL's interpolation weight",
            "",
            "w(d) = exp(−λ_w·d) of the nearest segment's chunk, per chunk of every rollout (RICL_G should "
            "sit mostly below 0.5, RICL_R mostly above); the share at the cap is where w was clipped.",
            "",
            wt,
        ]
    tt = training_table(info.get("training") or {})
    if tt:
        parts += [
            "",
            "## Training (fit-policy)",
            "",
            "Loss and, for methods with the contextual adherence loss, L_rel and L_irrel, over the last 10 % "
            "of the steps; and over every step, how often the hinge max(0, m − (L_irrel − L_rel)) was "
            "active: the share of steps (`adherence.hinge: batch`, one hinge per batch) or the mean share "
            "of samples per step (`sample`, one hinge per sample). "
            "Losses of different objectives are on different scales and not compared: `training.png` "
            "draws one panel per objective.",
            "",
            tt,
        ]
        if (training_png := figures.get("training")) is not None:
            parts += ["", f"![training curves]({training_png.name})"]
    if (losses_png := figures.get("losses")) is not None:
        parts += [
            "",
            "Per-step training loss of every training stage (faint: each step; solid: moving average; "
            "dashed: L_irrel), from the CSVs under each stage's `logs/` (`step, loss, …, lr, grad_norm, "
            "steps_per_s`):",
            "",
            f"![per-step training losses]({losses_png.name})",
        ]
    parts += [
        "",
        "## Retrieval",
        "",
        "Alignment accuracy: for two context demonstrations of a held-out task, the share "
        "of one's segments whose top-1 segment in the other is the DTW-aligned one, within ±1 stride; "
        "chance: the same for a top-1 drawn at random (short demonstrations make ±1 stride a wide window).",
        "",
        retrieval_table(evaluation),
        "",
    ]
    cl = closed_loop_table(evaluation)
    if cl:
        parts += [
            "### Retrieval in the rollouts, over time",
            "",
            "Each chunk's top-1 segment: the share from the running task, for the first chunk of each "
            "trial, per fifth of the step budget (in brackets: the mean |segment start − rollout step| in "
            "control steps over those from the running task) and in successful / failed trials. "
            "`ravla report diagnose` gives the same share for queries from demonstration frames.",
            "",
            cl,
            "",
        ]
    dev = deviation_table(evaluation)
    if dev:
        parts += [
            "### Executed chunk against the retrieved chunk",
            "",
            "Per executed step, the ℓ2 distance in normalised action units (z-scores) between the action "
            "the policy executed and the same step of its top-1 retrieved chunk A'_1, averaged over chunks: "
            "0 for `replay`; how far a head moves the rollout off the behaviour it retrieved.",
            "",
            dev,
            "",
        ]
    parts += [
        "## Latency per action chunk (retrieval included)",
        "",
        f"Timed inside the rollouts ({evaluation.get('workers', 1)} rollout process(es) sharing the machine's "
        "cores with the renderer), the first chunk of each trial left out.",
        "",
        latency_table(evaluation),
    ]
    lk = latency_k_table(evaluation)
    if lk:
        parts += [
            "",
            "Median latency per chunk with K segments given explicitly (figure 6; random buffer "
            "segments, one process, after a warm-up call):",
            "",
            lk,
        ]
    parts += [
        "",
        "## Figures",
        "",
        *[f"![{k}]({p.name})" for k, p in figures.items() if p is not None and k not in ("training", "losses")],
    ]
    if videos:
        parts += ["", "## Rollout videos", ""]
        parts += [
            f"- {x['method']} · {x['task']} · {x['outcome']} (seed {x['seed']}, {x['steps']} steps): "
            f"[{x['gif']}]({x['gif']})"
            for x in videos
        ]
    view = info.get("view") or {}
    if view.get("index"):
        parts += [
            "",
            "## Rollout viewer",
            "",
            f"[{view['index']}]({view['index']}) ({view.get('rollouts', 0)} rollouts, "
            f"{(view.get('bytes') or 0) / 1e6:.1f} MB; opens from disk): every kept rollout frame by frame, "
            "the methods side by side on each seed, each chunk's retrieved segments and its actions against "
            "the retrieved chunk. `ravla report view STORE --buffer context` adds the buffer's episodes.",
        ]
    parts += ["", "## Seeds", ""]
    for t in tasks:
        s = evaluation["seeds"][t]
        parts.append(
            f"- {t}: evaluation seeds {s[0]}–{s[-1]} ({len(s)})"
            if s == list(range(s[0], s[0] + len(s)))
            else f"- {t}: evaluation seeds {s}"
        )
    ctxinfo = evaluation.get("context") or {}
    for t, s in (ctxinfo.get("seeds") or {}).items():
        parts.append(f"- {t}: context demonstrations' seeds {s}")
    return "\n".join(parts) + "\n"
