"""The evaluate stage's guards and the quickstart end to end (reduced), through the real CLI."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from ravla.errors import RavlaError
from ravla.spec import load_spec
from ravla.stages.context import StageContext
from ravla.stages.evaluate import run as evaluate
from ravla.store.memory import MemoryStore

ROOT = Path(__file__).parents[2]
QUICKSTART = ROOT / "configs" / "quickstart.yaml"


def _ctx(store, *overrides):
    """The quickstart spec with close-drawer held out, whatever task the quickstart itself holds out."""
    return StageContext(load_spec(QUICKSTART, ["tasks.held_out=[close-drawer]", *overrides]), store, "evaluate")


def _context_store(episode_factory, per_task):
    """A store holding ``per_task[task]`` context demonstrations of each task, seeds 10 000 + i."""
    store = MemoryStore()
    with store.writer():
        for task, n in per_task.items():
            for i in range(n):
                store.episodes.append(episode_factory(task=task, seed=10_000 + i, split="context"))
    return store


def test_refuses_without_enough_context_demonstrations(episode_factory):
    store = _context_store(episode_factory, {"close-drawer": 1})
    with pytest.raises(RavlaError, match=r"context.demos_per_task.*'close-drawer' has 1 context"):
        evaluate(_ctx(store))


def test_short_context_skip_leaves_out_only_the_short_task(episode_factory):
    from ravla.stages.evaluate import check_context

    store = _context_store(episode_factory, {"close-drawer": 3, "press-pedal": 1})
    both = ("tasks.held_out=[close-drawer,press-pedal]", "context.demos_per_task=3")
    ctx = _ctx(store, *both, "evaluate.short_context=skip")
    context, short = check_context(ctx, ctx.tasks("held_out"), [100_000])
    assert context == {"close-drawer": [0, 1, 2]}
    assert short == {"press-pedal": "1 of 3 context demonstrations"}
    # the default still refuses, naming the task and the way out
    ctx = _ctx(store, *both)
    with pytest.raises(RavlaError, match=r"'press-pedal' has 1 context.*short_context: skip"):
        check_context(ctx, ctx.tasks("held_out"), [100_000])


def test_refuses_evaluation_seeds_that_a_stored_episode_used(episode_factory):
    store = _context_store(episode_factory, {"close-drawer": 3})
    with store.writer():
        store.episodes.append(episode_factory(task="close-drawer", seed=100_001, split="context"))
    with pytest.raises(RavlaError, match="evaluation seed.*100001"):
        evaluate(_ctx(store))


def test_in_distribution_tasks_get_a_buffer_of_their_own_context_demonstrations(episode_factory):
    from ravla.stages.evaluate import check_context

    store = _context_store(episode_factory, {"close-drawer": 4, "open-drawer": 4})
    with store.writer():  # a training episode of the in-distribution task never enters its buffer
        store.episodes.append(episode_factory(task="open-drawer", seed=0, split="train"))
    ctx = _ctx(store, "tasks.in_distribution=[open-drawer]")
    assert ctx.evaluated_tasks() == ["close-drawer", "open-drawer"]
    context, short = check_context(ctx, ctx.evaluated_tasks(), [100_000])
    assert context == {"close-drawer": [0, 1, 2, 3], "open-drawer": [4, 5, 6, 7]} and short == {}


def test_collect_refuses_an_in_distribution_task_that_is_not_trained(tmp_path):
    from ravla.stages.collect import run as collect
    from ravla.store import open_store

    spec = load_spec(QUICKSTART, [f"store.root={tmp_path}", "tasks.in_distribution=[press-pedal]"])
    store = open_store(spec)
    with store.writer(), pytest.raises(RavlaError, match=r"in-distribution task\(s\) press-pedal are not training"):
        collect(StageContext(spec, store, "collect"))
    assert len(store.episodes) == 0


@pytest.mark.slow
def test_quickstart_reduced_runs_and_prints_the_table(tmp_path):
    """The README's command on configs/quickstart.yaml, cut to seconds per stage."""
    overrides = [
        f"store.root={tmp_path}",
        "tasks.train=[open-drawer, press-button]",
        "source.demos_per_task=2",
        "context.demos_per_task=2",
        "pretrain.steps=2",
        "fit_retriever.steps=2",
        "fit_policy.steps=2",
        "evaluate.trials_per_task=1",
        "evaluate.sctx_samples=8",
        "evaluate.latency_runs=1",
        "evaluate.latency_ks=[1, 2]",  # the task's own max_steps: the expert at teleoperation pace needs ~140
    ]
    args = [sys.executable, "-m", "ravla.cli", "compose", str(QUICKSTART)]
    for o in overrides:
        args += ["-o", o]
    env = {**os.environ, "COLUMNS": "200"}  # rich's width where stdout is not a terminal: no wrapped rows
    r = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    # the ending: the stage table, one rounded line per stage and the total, then the results table
    stages = {m.group(1): line for line in lines if (m := re.match(r"│ ([a-z-]+) +│ ran ", line))}
    assert list(stages) == ["collect", "pretrain", "encode", "fit-retriever", "fit-policy", "evaluate", "report"]
    assert re.search(r"│ 2 steps on \d+ segments \(4 episodes\), loss [\d.]+ → [\d.]+ +│", stages["pretrain"])
    encode = r"│ train \d+ segments \(4 episodes\), context \d+ \(2 episodes\), [\d.]+ [kM]B +│"
    assert re.search(encode, stages["encode"])
    assert re.search(r"│ default: 2 steps, loss [\d.]+ → [\d.]+, held-out alignment", stages["fit-retriever"])
    fit_policy = r"│ 2 steps: ricl-r loss [\d.]+ → [\d.]+, ra-vla loss [\d.]+ → [\d.]+; vanilla"
    assert re.search(fit_policy, stages["fit-policy"])
    summaries = " ".join(line.split("│")[4] for line in stages.values())
    assert "…" not in summaries and "=" not in summaries
    digits = [re.sub(r"\D", "", x).lstrip("0") for x in re.findall(r"\d+\.\d+", summaries)]
    assert digits and all(len(d) <= 3 for d in digits), summaries  # rounded: 2.46, 0.0741, 53.2
    assert any(re.match(r"│ total +│ +│ +[\d.]+ │", line) for line in lines)
    assert not any(line.startswith("| ") for line in lines)  # no Markdown table
    assert any("press-pedal: touch pedal" in line and "press-pedal: success" in line for line in lines)
    for method in ("expert (reference)", "random (reference)", "vanilla ", "ricl-r ", "ra-vla ", "replay (reference)"):
        assert any(re.match(rf"│ {re.escape(method)}.*│ +\d+% [01]/1 │$", line) for line in lines), method
    assert any(line.startswith("References, not ranked — expert: the scripted expert") for line in lines)
    report = tmp_path / "quickstart" / "report"
    results = json.loads((report / "results.json").read_text())
    ev = results["evaluation"]
    # every stage's outputs check out, and an export of the evaluated store carries its results
    store = tmp_path / "quickstart"
    ok = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "buffer", "verify", str(store)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert ok.returncode == 0 and "stage output file(s)" in ok.stdout, ok.stderr
    summary = json.loads((store / "report" / "manifest.json").read_text())["summary"]
    assert summary["report"] == str(report / "report.md")  # named where it is, not where it was written
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ravla.cli",
            "export",
            str(store),
            "--method",
            "ra-vla",
            "--out",
            str(tmp_path / "bundle"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr
    card = (tmp_path / "bundle" / "README.md").read_text()
    rate = ev["methods"]["ra-vla"]["rates"]["average"]["success"]["rate"]
    assert f"success rate on the held-out tasks: {rate} (" in card
    assert ev["held_out"] == ["press-pedal"] and ev["seeds"]["press-pedal"] == [100_000]
    assert ev["methods"]["expert"]["rates"]["tasks"]["press-pedal"]["success"]["successes"] == 1
    assert ev["methods"]["ra-vla"]["sctx"]["n"] == 8
    assert ev["methods"]["ra-vla"]["alignment"]["segments"] > 0
    assert ev["methods"]["vanilla"]["sctx"] is None  # vanilla has no context to vary
    assert (report / "report.md").is_file() and list((report / "videos").glob("*.gif"))
    # RICL's weight per chunk, and fit-policy's curves, reach results.json and the report
    w = ev["methods"]["ricl-r"]["interpolation"]
    assert w["n"] > 0 and 0 < w["mean"] < 1 and w["cap"] == 0.95 and 0 <= w["at_cap"] <= 1
    assert ev["methods"]["ra-vla"]["interpolation"] == {"n": 0}
    assert ev["methods"]["replay"]["reference"] is True
    curve = results["training"]["ra-vla"]["curve"]
    assert curve and {"rel", "irrel", "hinge"} <= set(curve[0])
    text = (report / "report.md").read_text()
    assert "RICL's interpolation weight" in text and "hinge active" in text and (report / "training.png").is_file()
