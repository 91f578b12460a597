"""The results table ``ravla compose`` ends with: a rich table, not Markdown; rates rounded with their
trials; the reference rows (expert, random, replay) marked and explained under it; the best learned
method in bold, and when no learned method beats random a line that says so instead."""

from __future__ import annotations

import io
import re

from rich.console import Console

from ravla.evaluate.report import main_results, main_table
from ravla.evaluate.terminal import results_table

TRIALS = 6


def _rate(successes: int) -> dict:
    return {"rate": successes / TRIALS, "successes": successes, "trials": TRIALS, "ci95": [0.0, 1.0]}


def _method(success: int, subgoal: int, **info) -> dict:
    cell = {"success": _rate(success), "subgoal": _rate(subgoal)}
    return {**info, "rates": {"tasks": {"close-drawer": cell}, "groups": {}, "average": cell}}


def evaluation(**successes: int) -> dict:
    """The quickstart's rows; ``successes`` per method out of 6 (the issue's run by default)."""
    s = {"expert": 6, "random": 3, "vanilla": 0, "ricl-r": 0, "ra-vla": 2, "replay": 3, **successes}
    return {
        "held_out": ["close-drawer"],
        "subgoals": {"close-drawer": "touch drawer"},
        "in_distribution": [],
        "trials_per_task": TRIALS,
        "methods": {
            "expert": _method(s["expert"], 6, kind="expert", k=None),
            "random": _method(s["random"], 4, kind="random", k=None, reference=True),
            "vanilla": _method(s["vanilla"], 2, kind="method", grounding={"kind": "none"}, reference=False),
            "ricl-r": _method(s["ricl-r"], 3, kind="method", grounding={"kind": "ricl"}, reference=False),
            "ra-vla": _method(s["ra-vla"], 5, kind="method", grounding={"kind": "pairwise"}, reference=False),
            "replay": _method(s["replay"], 5, kind="method", grounding={"kind": "replay"}, reference=True),
        },
    }


def render(ev: dict, color: bool = False) -> str:
    text = io.StringIO()
    Console(file=text, width=140, force_terminal=color, color_system="standard" if color else None).print(
        results_table(main_results(ev))
    )
    return text.getvalue()


def rows(out: str) -> dict[str, str]:
    """The table's rows by method, as printed (with the terminal's escape codes when coloured)."""
    plain = re.compile(r"\x1b\[[0-9;]*m")
    return {m.group(1): line for line in out.splitlines() if (m := re.match(r"│ ([\w-]+)", plain.sub("", line)))}


def test_the_table_is_drawn_not_markdown_with_rounded_rates_and_their_trials():
    out = render(evaluation())
    assert "*" not in out and "| ---" not in out  # no Markdown emphasis or pipes
    assert "close-drawer: touch drawer" in out and "close-drawer: success" in out
    r = rows(out)
    assert "33% 2/6" in r["ra-vla"] and "83% 5/6" in r["ra-vla"]  # success, sub-goal
    assert not re.search(r"\d\.\d{3}", out)  # no 0.333 / 0.3333


def test_references_are_marked_and_explained_under_the_table():
    out = render(evaluation(**{"ra-vla": 4}))
    r = rows(out)
    for ref in ("expert", "random", "replay"):
        assert f"{ref} (reference)" in r[ref]
    for learned in ("vanilla", "ricl-r", "ra-vla"):
        assert "reference" not in r[learned]
    caption = " ".join(out.split("References, not ranked", 1)[1].split())
    assert "expert: the scripted expert" in caption and "random: uniformly random actions" in caption
    assert "replay: the nearest retrieved chunk executed as it is" in caption
    assert "Best learned method (bold): ra-vla, 67% average, above random's 50%" in caption


def test_the_best_learned_method_is_bold_never_a_reference():
    out = render(evaluation(**{"ra-vla": 4, "replay": 5}), color=True)  # replay (a reference) above ra-vla
    r = rows(out)
    bold = "\x1b[1m"
    assert bold + "ra-vla" in r["ra-vla"] and re.search(r"\x1b\[1m *67% 4/6", r["ra-vla"])
    assert bold not in r["replay"] and bold not in r["expert"] and bold not in r["ricl-r"]


def test_when_no_learned_method_beats_random_the_line_says_so_and_nothing_is_bold():
    ev = evaluation()  # the run: ra-vla 2/6, random and replay 3/6
    out = render(ev, color=True)
    assert "\x1b[1m" not in "".join(rows(out).values())
    assert "No learned method beats random (50% average): none is marked best." in " ".join(out.split())
    assert main_results(ev)["verdict"] == "not-above-random"
    # report.md's table follows the same rule: no bold on a learned row at or below random
    assert "**" not in main_table(ev)
    assert "**0.667**" in main_table(evaluation(**{"ra-vla": 4}))
    # the quickstart's one-trial run: random succeeded, no learned method did
    one = render(evaluation(random=6, **{"ra-vla": 0, "replay": 0}))
    assert "No learned method beats random (100% average): none is marked best." in " ".join(one.split())


def test_a_run_with_only_training_tasks_is_titled_in_distribution_not_held_out():
    held = render(evaluation())
    assert "success on held-out tasks" in held and "in distribution" not in held.splitlines()[0]
    ev = {**evaluation(), "in_distribution": ["close-drawer"]}  # a sizing run: every task is a training task
    out = render(ev)
    assert out.strip().splitlines()[0].strip() == "success in distribution (training tasks)"
    assert "held-out" not in out
