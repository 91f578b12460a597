"""The report's figures: one colour per method across figures, one loss panel per objective."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pytest
from matplotlib.colors import to_hex
from matplotlib.container import BarContainer

from ravla.evaluate import plots

TASKS = ["open-drawer", "touch-drawer"]


def _method(kind: str, rate: float, *, k: int | None = None, sctx: float | None = None, **more) -> dict:
    cell = {"success": {"rate": rate, "ci95": [max(0.0, rate - 0.2), min(1.0, rate + 0.2)]}}
    return {
        "kind": kind,
        "k": k,
        "rates": {"tasks": dict.fromkeys(TASKS, cell), "average": cell},
        "latency_ms": {"n": 4, "median": 10.0 + (k or 0), "p10": 9.0, "p90": 12.0 + (k or 0)},
        "sctx": None if sctx is None else {"mean": sctx},
        "grounding": {"kind": kind if kind != "method" else more.pop("grounding", "none")},
        **more,
    }


def _curve(scale: float, adherence: bool = False) -> list[dict]:
    out = []
    for step in (10, 20, 30):
        p = {"step": step, "loss": scale / step, "rel": scale / step}
        if adherence:
            p.update(irrel=2 * scale / step, hinge=0.5)
        out.append(p)
    return out


@pytest.fixture
def report():
    # the evaluation's order puts the references first, the training summary has the learned methods
    # only: drawn each with matplotlib's own colour cycle, ricl-r was C2 in the bars and C0 in training.png
    evaluation = {
        "held_out": TASKS,
        "trials_per_task": 3,
        "methods": {
            "expert": _method("expert", 1.0),
            "replay": _method("method", 0.5, k=1, reference=True, grounding="replay"),
            "ricl-r": _method("method", 0.2, k=4, sctx=0.1, grounding="ricl"),
            "ra-vla": _method("method", 0.3, k=4, sctx=0.4, grounding="pairwise"),
            "vanilla": _method("method", 0.1, k=0, sctx=None),
        },
    }
    training = {
        "ricl-r": {"curve": _curve(15.0), "grounding": "ricl", "adherence": False, "interpolation": {"n": 9}},
        "ra-vla": {"curve": _curve(0.13, adherence=True), "grounding": "pairwise", "adherence": True},
        "vanilla": {"curve": _curve(0.1), "grounding": "none", "adherence": False},
        "pairwise-plain": {"curve": _curve(0.12), "grounding": "pairwise", "adherence": False},
    }
    return evaluation, training


def _bar_colors(fig) -> dict[str, str]:
    ax = fig.axes[0]
    return {c.get_label(): to_hex(c.patches[0].get_facecolor()) for c in ax.containers if isinstance(c, BarContainer)}


def _line_colors(fig) -> dict[str, str]:
    out: dict[str, str] = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            if not line.get_label().startswith("_"):
                out.setdefault(line.get_label(), to_hex(line.get_color()))
    return out


def test_a_method_has_the_same_colour_in_every_figure(report):
    evaluation, training = report
    colors = plots.report_colors(evaluation, training)
    bars = plots.success_per_task_figure(evaluation, colors)
    curves = plots.training_figure(training, colors)
    points = plots.sctx_vs_success_figure(evaluation, colors)
    try:
        in_bars, in_training = _bar_colors(bars), _line_colors(curves)
        in_points = {c.get_label(): to_hex(c.get_facecolor()[0]) for c in points.axes[0].collections}
        for name in ("ricl-r", "ra-vla", "vanilla"):
            assert in_bars[name] == in_training[name] == colors[name], name
        assert in_points["ricl-r"] == in_bars["ricl-r"] and in_points["ra-vla"] == in_bars["ra-vla"]
        # each method its own colour; the references in greys, apart from the learned methods
        assert len(set(in_bars.values())) == len(in_bars)
        grey = {colors["expert"], colors["replay"]}
        assert all(to_hex(c) in plots.REFERENCE_GREYS for c in grey)
        assert not grey & {colors[n] for n in ("ricl-r", "ra-vla", "vanilla", "pairwise-plain")}
    finally:
        for fig in (bars, curves, points):
            plt.close(fig)


def test_a_figure_drawn_on_its_own_still_colours_each_method_once(report):
    evaluation, _ = report
    fig = plots.success_per_task_figure(evaluation)
    try:
        assert len(set(_bar_colors(fig).values())) == len(evaluation["methods"])
    finally:
        plt.close(fig)


def test_training_png_has_one_loss_panel_per_objective(report):
    _, training = report
    fig = plots.training_figure(training)
    try:
        loss_axes = [ax for ax in fig.axes if ax.get_ylabel().startswith("loss: ")]
        on = {ax.get_ylabel(): sorted(line.get_label() for line in ax.get_lines()) for ax in loss_axes}
        # RICL's blended target, the adherence loss and plain L_rel: three objectives, three y axes;
        # the two methods trained on plain L_rel share theirs
        assert len(loss_axes) == 3
        assert sorted(on.values()) == [["pairwise-plain", "vanilla"], ["ra-vla"], ["ricl-r"]]
        ricl = next(label for label, names in on.items() if names == ["ricl-r"])
        assert "(1 − w)" in ricl and "L_adhere" not in ricl
        assert "L_adhere" in next(label for label, names in on.items() if names == ["ra-vla"])
        # and the adherence panels: L_rel / L_irrel, the hinge's active share
        assert len(fig.axes) == 3 + 2
    finally:
        plt.close(fig)
