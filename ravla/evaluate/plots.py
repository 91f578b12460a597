"""The report's figures, drawn with matplotlib's Agg backend (no display needed).

- success per task and method, with Wilson 95% intervals (tables 1 and 2 as bars);
- latency per chunk vs retrieved segments K, one line per grounding scheme (figure 6);
- S_ctx vs success rate, one point per method (table 3's trend);
- fit-policy's training curves: one panel per objective (methods trained on the same loss share
  it: RICL's blended target and the adherence loss are other objectives than plain L_rel, on
  other scales), and for methods with the adherence loss L_rel, L_irrel and the share of steps
  whose hinge is active;
- every training stage's per-step loss, from the CSVs under each stage's ``logs/``.

Each method has one colour in every figure (``method_colors``): the learned methods from
matplotlib's tab10 in the evaluation's order, the references (expert, random, replay) in greys.
Each figure is drawn by its ``*_figure`` function and saved by the function named for it.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import to_hex  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

Colors = dict[str, str]  # method (or training run) name -> "#rrggbb"

REFERENCE_GREYS = ("#333333", "#777777", "#aaaaaa", "#cccccc")


def method_colors(names: Iterable[str], references: Iterable[str] = ()) -> Colors:
    """One colour per name, for every figure of a report: the learned methods from tab10 (tab20 past
    ten) in the order given, the ``references`` in greys."""
    refs = set(references)
    unique = list(dict.fromkeys(names))
    learned = [n for n in unique if n not in refs]
    cmap = matplotlib.colormaps["tab10" if len(learned) <= 10 else "tab20"]
    palette = [cmap(i) for i in range(cmap.N)]
    out = {n: to_hex(palette[i % len(palette)]) for i, n in enumerate(learned)}
    out.update({n: REFERENCE_GREYS[i % len(REFERENCE_GREYS)] for i, n in enumerate(n for n in unique if n in refs)})
    return out


def report_colors(
    evaluation: dict[str, Any],
    training: dict[str, Any] | None = None,
    logs: dict[str, dict[str, Path]] | None = None,
) -> Colors:
    """The colours of a report: every evaluated method (references as the results table marks them:
    the expert and the reference rows), then any training run not evaluated."""
    methods = evaluation.get("methods") or {}
    refs = [n for n, m in methods.items() if m.get("kind") == "expert" or m.get("reference")]
    runs = [n for stage in (logs or {}).values() for n in sorted(stage)]
    return method_colors([*methods, *(training or {}), *runs], refs)


def _complete(colors: Colors | None, names: Iterable[str]) -> Colors:
    """``colors`` with a colour for each of ``names`` it lacks (a figure drawn on its own)."""
    names = list(names)
    have = dict(colors or {})
    missing = [n for n in names if n not in have]
    if missing:
        spare = method_colors([*have, *missing])
        have.update({n: spare[n] for n in missing})
    return have


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def success_per_task(evaluation: dict[str, Any], path: Path, colors: Colors | None = None) -> Path:
    return _save(success_per_task_figure(evaluation, colors), path)


def success_per_task_figure(evaluation: dict[str, Any], colors: Colors | None = None) -> Figure:
    tasks = list(evaluation["held_out"])
    methods = list(evaluation["methods"])
    colors = _complete(colors, methods)
    cols = tasks + (["average"] if len(tasks) > 1 else [])
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(max(5.0, 1.4 * len(cols) * max(1, len(methods)) ** 0.5), 3.6), dpi=120)
    x = np.arange(len(cols))
    for i, name in enumerate(methods):
        r = evaluation["methods"][name]["rates"]
        cells = [r["tasks"][t]["success"] for t in tasks] + ([r["average"]["success"]] if len(tasks) > 1 else [])
        vals = np.array([c["rate"] for c in cells])
        lo = np.array([c["ci95"][0] for c in cells])
        hi = np.array([c["ci95"][1] for c in cells])
        ax.bar(
            x + (i - (len(methods) - 1) / 2) * width,
            vals,
            width,
            label=name,
            color=colors[name],
            yerr=np.stack([np.clip(vals - lo, 0, None), np.clip(hi - vals, 0, None)]),
            capsize=2,
        )
    ax.set_xticks(x, cols, rotation=20, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(f"held-out success, {evaluation['trials_per_task']} trials per task")
    ax.legend(fontsize=7, ncols=min(4, len(methods)))
    return fig


def latency_vs_k(evaluation: dict[str, Any], path: Path, colors: Colors | None = None) -> Path:
    return _save(latency_vs_k_figure(evaluation, colors), path)


def latency_vs_k_figure(evaluation: dict[str, Any], colors: Colors | None = None) -> Figure:
    """One curve per method timed at several K (its context hooks); else one point per method at its K,
    joined (grey, dashed) per grounding scheme."""
    colors = _complete(colors, evaluation["methods"])
    fig, ax = plt.subplots(figsize=(5, 3.4), dpi=120)
    points: dict[str, list[tuple[int, float, float, float, str]]] = {}
    drawn = 0
    for name, m in evaluation["methods"].items():
        curve = {int(k): v for k, v in (m.get("latency_by_k") or {}).items() if v.get("n")}
        if len(curve) > 1:
            ks = sorted(curve)
            med = np.array([curve[k]["median"] for k in ks])
            err = np.stack([med - [curve[k]["p10"] for k in ks], np.array([curve[k]["p90"] for k in ks]) - med])
            ax.errorbar(ks, med, yerr=err, marker="o", capsize=3, label=name, color=colors[name])
            drawn += 1
            continue
        lat = m["latency_ms"]
        if m.get("k") is None or not lat.get("n"):
            continue
        scheme = (m.get("grounding") or {}).get("kind", m.get("kind", "?"))
        points.setdefault(scheme, []).append((int(m["k"]), lat["median"], lat["p10"], lat["p90"], name))
    for scheme, pts in sorted(points.items()):
        pts.sort()
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "--", color="0.6", linewidth=1, label=f"{scheme} (rollouts)")
        for k, mid, p10, p90, name in pts:
            ax.errorbar([k], [mid], yerr=[[mid - p10], [p90 - mid]], marker="s", capsize=3, color=colors[name])
            ax.annotate(name, (k, mid), fontsize=6, xytext=(3, 3), textcoords="offset points", color=colors[name])
        drawn += 1
    ax.set_xlabel("context segments K")
    ax.set_ylabel("latency per chunk, ms (median, p10-p90)")
    ax.set_title("latency per action chunk vs K")
    if drawn:
        ax.legend(fontsize=7)
    return fig


def sctx_vs_success(evaluation: dict[str, Any], path: Path, colors: Colors | None = None) -> Path:
    return _save(sctx_vs_success_figure(evaluation, colors), path)


def sctx_vs_success_figure(evaluation: dict[str, Any], colors: Colors | None = None) -> Figure:
    colors = _complete(colors, evaluation["methods"])
    fig, ax = plt.subplots(figsize=(5, 3.4), dpi=120)
    for name, m in evaluation["methods"].items():
        s = (m.get("sctx") or {}).get("mean")
        if s is None:
            continue
        rate = m["rates"]["average"]["success"]["rate"]
        ax.scatter([s], [rate], color=colors[name], label=name)
        ax.annotate(name, (s, rate), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("relative contextual sensitivity S_ctx")
    ax.set_ylabel("average success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("S_ctx vs success (table 3)")
    return fig


def objective(summary: dict[str, Any]) -> str:
    """What a method's fit-policy loss is, from its summary: the flow target (A, or for a blending
    scheme such as RICL the blended (A − w·A'_1)/(1 − w)) and whether the adherence term is added."""
    target = "(A − w·A'₁)/(1 − w)" if summary.get("interpolation") is not None else "A"
    return f"L_rel{' + λ·L_adhere' if summary.get('adherence') else ''}, flow to {target}"


def training_curves(training: dict[str, Any], path: Path, colors: Colors | None = None) -> Path | None:
    fig = training_figure(training, colors)
    return None if fig is None else _save(fig, path)


def training_figure(training: dict[str, Any], colors: Colors | None = None) -> Figure | None:
    """training: {method: {"curve": [{"step", "loss", "rel", ["irrel", "hinge"]}, ...], "adherence",
    "interpolation"}} (fit-policy's summary): one loss panel per objective, each with its own y axis
    (losses of different objectives are not comparable: RICL's blended target is on another scale),
    then for methods with the adherence loss L_rel and L_irrel, and the share of steps with an active
    hinge."""
    curves = {n: t["curve"] for n, t in training.items() if t.get("curve")}
    if not curves:
        return None
    colors = _complete(colors, curves)
    groups: dict[str, list[str]] = {}
    for name in curves:
        groups.setdefault(objective(training[name]), []).append(name)
    adhere = {n: c for n, c in curves.items() if "hinge" in c[0]}
    cols = len(groups) + (2 if adhere else 0)
    fig, axes = plt.subplots(1, cols, figsize=(4.2 * cols, 3.2), dpi=120, squeeze=False)
    for ax, (obj, names) in zip(axes[0], groups.items(), strict=False):
        for name in names:
            c = curves[name]
            ax.plot([p["step"] for p in c], [p["loss"] for p in c], label=name, color=colors[name])
        ax.set_xlabel("fit-policy step")
        ax.set_ylabel(f"loss: {obj}", fontsize=8)
        if all(p["loss"] > 0 for n in names for p in curves[n]):
            ax.set_yscale("log")
        ax.legend(fontsize=7)
    if adhere:
        ax_l, ax_h = axes[0, len(groups)], axes[0, len(groups) + 1]
        for name, c in adhere.items():
            steps = [p["step"] for p in c]
            ax_l.plot(steps, [p["rel"] for p in c], color=colors[name], label=f"{name} L_rel")
            ax_l.plot(steps, [p["irrel"] for p in c], "--", color=colors[name], label=f"{name} L_irrel")
            ax_h.plot(steps, [p["hinge"] for p in c], color=colors[name], label=name)
        ax_l.set_yscale("log")
        ax_l.set_xlabel("fit-policy step")
        ax_l.set_ylabel("L_rel, L_irrel", fontsize=8)
        ax_l.set_title("L_rel (solid) and L_irrel (dashed)", fontsize=9)
        ax_l.legend(fontsize=6)
        ax_h.set_ylim(-0.05, 1.05)
        ax_h.set_xlabel("fit-policy step")
        ax_h.set_ylabel("share of steps", fontsize=8)
        ax_h.set_title("share of steps with an active hinge", fontsize=9)
        ax_h.legend(fontsize=7)
    return fig


def training_steps(logs: dict[str, dict[str, Path]], path: Path, colors: Colors | None = None) -> Path | None:
    fig = training_steps_figure(logs, colors)
    return None if fig is None else _save(fig, path)


def training_steps_figure(logs: dict[str, dict[str, Path]], colors: Colors | None = None) -> Figure | None:
    """logs: {stage: {run: its metrics CSV}} (``ravla.train.metrics``): one panel per stage, every
    run's per-step loss (faint) and its moving average; L_irrel dashed where the run has it."""
    from ravla.train.metrics import read_csv

    stages = {s: runs for s, runs in logs.items() if runs}
    if not stages:
        return None
    colors = _complete(colors, [n for runs in stages.values() for n in sorted(runs)])
    fig, axes = plt.subplots(1, len(stages), figsize=(4.2 * len(stages), 3.2), dpi=120, squeeze=False)
    for ax, (stage, runs) in zip(axes[0], stages.items(), strict=True):
        for name, csv in sorted(runs.items()):
            cols = read_csv(csv)
            if not cols.get("loss"):
                continue
            steps, loss = np.asarray(cols["step"]), np.asarray(cols["loss"])
            ax.plot(steps, loss, alpha=0.25, linewidth=0.7, color=colors[name])
            ax.plot(steps, _smooth(loss), color=colors[name], label=name)
            if cols.get("irrel"):
                ax.plot(steps, _smooth(np.asarray(cols["irrel"])), "--", color=colors[name], label=f"{name} L_irrel")
        ax.set_xlabel(f"{stage} step")
        ax.set_ylabel("training loss")
        if ax.lines and all(np.all(line.get_ydata() > 0) for line in ax.lines):
            ax.set_yscale("log")
        ax.set_title(stage, fontsize=9)
        ax.legend(fontsize=6)
    return fig


def _smooth(x: np.ndarray) -> np.ndarray:
    """Moving average over a 50th of the run (at least 1 step), as long as ``x``."""
    w = max(1, len(x) // 50)
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.empty_like(x, dtype=float)
    for i in range(len(x)):
        lo = max(0, i + 1 - w)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out
