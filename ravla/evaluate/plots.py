"""The report's figures, drawn with matplotlib's Agg backend (no display needed).

- success per task and method, with Wilson 95% intervals (tables 1 and 2 as bars);
- latency per chunk vs retrieved segments K, one line per grounding scheme (figure 6);
- S_ctx vs success rate, one point per method (table 3's trend);
- fit-policy's training curves: the loss of every method, and for methods with the adherence
  loss L_rel, L_irrel and the share of steps whose hinge is active;
- every training stage's per-step loss, from the CSVs under each stage's ``logs/``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def success_per_task(evaluation: dict[str, Any], path: Path) -> Path:
    tasks = list(evaluation["held_out"])
    methods = list(evaluation["methods"])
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
            yerr=np.stack([np.clip(vals - lo, 0, None), np.clip(hi - vals, 0, None)]),
            capsize=2,
        )
    ax.set_xticks(x, cols, rotation=20, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(f"held-out success, {evaluation['trials_per_task']} trials per task")
    ax.legend(fontsize=7, ncols=min(4, len(methods)))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def latency_vs_k(evaluation: dict[str, Any], path: Path) -> Path:
    """One curve per method timed at several K (its context hooks); else one point per method at its K,
    joined per grounding scheme."""
    fig, ax = plt.subplots(figsize=(5, 3.4), dpi=120)
    points: dict[str, list[tuple[int, float, float, float, str]]] = {}
    drawn = 0
    for name, m in evaluation["methods"].items():
        curve = {int(k): v for k, v in (m.get("latency_by_k") or {}).items() if v.get("n")}
        if len(curve) > 1:
            ks = sorted(curve)
            med = np.array([curve[k]["median"] for k in ks])
            err = np.stack([med - [curve[k]["p10"] for k in ks], np.array([curve[k]["p90"] for k in ks]) - med])
            ax.errorbar(ks, med, yerr=err, marker="o", capsize=3, label=name)
            drawn += 1
            continue
        lat = m["latency_ms"]
        if m.get("k") is None or not lat.get("n"):
            continue
        scheme = (m.get("grounding") or {}).get("kind", m.get("kind", "?"))
        points.setdefault(scheme, []).append((int(m["k"]), lat["median"], lat["p10"], lat["p90"], name))
    for scheme, pts in sorted(points.items()):
        pts.sort()
        k = np.array([p[0] for p in pts])
        med = np.array([p[1] for p in pts])
        err = np.stack([med - np.array([p[2] for p in pts]), np.array([p[3] for p in pts]) - med])
        ax.errorbar(k, med, yerr=err, marker="s", linestyle="--", capsize=3, label=f"{scheme} (rollouts)")
        for p in pts:
            ax.annotate(p[4], (p[0], p[1]), fontsize=6, xytext=(3, 3), textcoords="offset points")
        drawn += 1
    ax.set_xlabel("context segments K")
    ax.set_ylabel("latency per chunk, ms (median, p10-p90)")
    ax.set_title("latency per action chunk vs K")
    if drawn:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def sctx_vs_success(evaluation: dict[str, Any], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(5, 3.4), dpi=120)
    for name, m in evaluation["methods"].items():
        s = (m.get("sctx") or {}).get("mean")
        if s is None:
            continue
        rate = m["rates"]["average"]["success"]["rate"]
        ax.scatter([s], [rate])
        ax.annotate(name, (s, rate), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("relative contextual sensitivity S_ctx")
    ax.set_ylabel("average success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("S_ctx vs success (table 3)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def training_curves(training: dict[str, Any], path: Path) -> Path | None:
    """training: {method: {"curve": [{"step", "loss", "rel", ["irrel", "hinge"]}, ...]}} (fit-policy's summary)."""
    curves = {n: t["curve"] for n, t in training.items() if t.get("curve")}
    if not curves:
        return None
    adhere = {n: c for n, c in curves.items() if "hinge" in c[0]}
    cols = 3 if adhere else 1
    fig, axes = plt.subplots(1, cols, figsize=(4.2 * cols, 3.2), dpi=120, squeeze=False)
    ax = axes[0, 0]
    for name, c in curves.items():
        ax.plot([p["step"] for p in c], [p["loss"] for p in c], label=name)
    ax.set_xlabel("fit-policy step")
    ax.set_ylabel("training loss")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    if adhere:
        ax_l, ax_h = axes[0, 1], axes[0, 2]
        for name, c in adhere.items():
            steps = [p["step"] for p in c]
            (line,) = ax_l.plot(steps, [p["rel"] for p in c], label=f"{name} L_rel")
            ax_l.plot(steps, [p["irrel"] for p in c], "--", color=line.get_color(), label=f"{name} L_irrel")
            ax_h.plot(steps, [p["hinge"] for p in c], label=name)
        ax_l.set_yscale("log")
        ax_l.set_xlabel("fit-policy step")
        ax_l.set_title("L_rel (solid) and L_irrel (dashed)", fontsize=9)
        ax_l.legend(fontsize=6)
        ax_h.set_ylim(-0.05, 1.05)
        ax_h.set_xlabel("fit-policy step")
        ax_h.set_title("share of steps with an active hinge", fontsize=9)
        ax_h.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def training_steps(logs: dict[str, dict[str, Path]], path: Path) -> Path | None:
    """logs: {stage: {run: its metrics CSV}} (``ravla.train.metrics``): one panel per stage, every
    run's per-step loss (faint) and its moving average; L_irrel dashed where the run has it."""
    from ravla.train.metrics import read_csv

    stages = {s: runs for s, runs in logs.items() if runs}
    if not stages:
        return None
    fig, axes = plt.subplots(1, len(stages), figsize=(4.2 * len(stages), 3.2), dpi=120, squeeze=False)
    for ax, (stage, runs) in zip(axes[0], stages.items(), strict=True):
        for name, csv in sorted(runs.items()):
            cols = read_csv(csv)
            if not cols.get("loss"):
                continue
            steps, loss = np.asarray(cols["step"]), np.asarray(cols["loss"])
            (raw,) = ax.plot(steps, loss, alpha=0.25, linewidth=0.7)
            ax.plot(steps, _smooth(loss), color=raw.get_color(), label=name)
            if cols.get("irrel"):
                ax.plot(steps, _smooth(np.asarray(cols["irrel"])), "--", color=raw.get_color(), label=f"{name} L_irrel")
        ax.set_xlabel(f"{stage} step")
        ax.set_ylabel("training loss")
        if ax.lines and all(np.all(line.get_ydata() > 0) for line in ax.lines):
            ax.set_yscale("log")
        ax.set_title(stage, fontsize=9)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _smooth(x: np.ndarray) -> np.ndarray:
    """Moving average over a 50th of the run (at least 1 step), as long as ``x``."""
    w = max(1, len(x) // 50)
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.empty_like(x, dtype=float)
    for i in range(len(x)):
        lo = max(0, i + 1 - w)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out
