"""Progress without a terminal: where stderr is a file or a pipe (a redirect, ``nohup``, CI) rich draws
no bar, so the CLI prints the bar's content as log lines (step, loss, rate, time left) every 10 % or
every 30 s; on a terminal the bar stays."""

from __future__ import annotations

import io
import re
import subprocess
import sys

import pytest
import torch
from rich.console import Console
from torch import nn

from ravla.cli import _Lines, _progress, _progress_factory
from ravla.spec import TrainSpec
from ravla.train.loop import train

torch.set_num_threads(1)
LINE = re.compile(
    r"^fit-policy m: step (\d+)/50 \((\d+)%\), loss (\d+\.\d{4}), ([\d.]+(?:e[+-]\d+)?) steps/s, "
    r"(\d+:\d\d:\d\d) elapsed, (\d+:\d\d:\d\d) left$"
)


def _train(progress, steps: int = 50, pause: float = 0.0) -> dict:
    import time

    w = nn.Parameter(torch.ones(3))

    def step(ids, gen):
        time.sleep(pause)
        return {"loss": (w**2).sum()}

    return train([w], TrainSpec(steps=steps, batch_size=4), 8, step, seed=0, progress=progress, desc="fit-policy m")


def test_without_a_terminal_a_training_loop_prints_step_loss_rate_and_time_left_every_tenth():
    text = io.StringIO()
    with _progress(Console(file=text, width=80)) as progress:  # a file: not a terminal
        summary = _train(_progress_factory(progress))
    lines = [line for line in text.getvalue().splitlines() if line]
    assert len(lines) == 10, lines  # one per 10 %, each on one line (not wrapped at 80 columns)
    got = [LINE.match(line) for line in lines]
    assert all(got), lines
    assert [int(m.group(1)) for m in got] == list(range(5, 51, 5))
    assert [int(m.group(2)) for m in got] == list(range(10, 101, 10))
    assert all(float(m.group(4)) > 0 for m in got)
    assert got[-1].group(6) == "0:00:00"  # nothing left at the end
    assert float(got[-1].group(3)) == pytest.approx(summary["curve"][-1]["loss"], abs=1e-4)  # the running loss


def test_a_slow_loop_prints_a_line_every_30_seconds_between_its_tenths():
    text = io.StringIO()
    now = [0.0]

    def clock():
        return now[0]

    lines = _Lines(Console(file=text, width=200), range(1000), 1000, "pretrain", clock=clock)
    lines.unit = "step"
    for _ in lines:
        now[0] += 7.0  # 7 s a step: 30 s pass long before a tenth (100 steps, 700 s)
        if len(text.getvalue().splitlines()) >= 3:
            break
    first = text.getvalue().splitlines()
    assert [line.split(",")[0] for line in first] == [
        "pretrain: step 5/1000 (0%)",
        "pretrain: step 10/1000 (1%)",
        "pretrain: step 15/1000 (1%)",
    ]
    assert first[0].endswith("0.143 steps/s, 0:00:35 elapsed, 1:56:05 left")


def test_a_loop_of_unknown_length_prints_its_count_and_rate():
    text = io.StringIO()
    now = [0.0]
    lines = _Lines(Console(file=text, width=200), iter(range(4)), None, "collect", every=30.0, clock=lambda: now[0])
    for _ in lines:
        now[0] += 31.0
    assert text.getvalue().splitlines()[0] == "collect: 1, 0.0323 it/s, 0:00:31 elapsed"


def test_on_a_terminal_the_bar_stays_and_no_log_lines_are_printed():
    text = io.StringIO()
    console = Console(file=text, force_terminal=True, width=160)
    with _progress(console) as progress:
        _train(_progress_factory(progress), steps=20, pause=0.03)  # long enough for rich to draw the bar
    out = text.getvalue()
    assert "━" in out and "fit-policy m" in out and "steps/s" in out  # the bar, with its rate column
    assert "loss " in out and " left" in out
    assert not re.search(r"fit-policy m: step \d+/20", out)  # no log lines


@pytest.mark.slow
def test_compose_with_stderr_to_a_file_prints_the_training_progress_as_lines(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(
        f"""name: lines
store: {{kind: zarr, root: {tmp_path / "stores"}}}
embodiment: {{kind: ur5e, image_size: 32}}
tasks: {{train: [press-button], held_out: [close-drawer]}}
source: {{kind: scripted, demos_per_task: 2}}
context: {{demos_per_task: 1}}
head: {{layers: 2, hidden: 32, heads: 2, horizon: 16, denoising_steps: 2}}
pretrain: {{steps: 20, batch_size: 8, threads: 1}}
"""
    )
    with open(tmp_path / "stderr.txt", "w") as stderr:  # a file, as under `> log 2>&1` or nohup
        r = subprocess.run(
            [sys.executable, "-m", "ravla", "compose", str(spec), "--until", "pretrain"],
            stderr=stderr,
            stdout=subprocess.DEVNULL,
            timeout=600,
            env={"OMP_NUM_THREADS": "1", **__import__("os").environ},
        )
    err = (tmp_path / "stderr.txt").read_text()
    assert r.returncode == 0, err[-3000:]
    steps = re.findall(r"^pretrain: step (\d+)/20 \(\d+%\), loss [\d.]+, [\d.e+-]+ steps/s, .* left$", err, re.M)
    assert steps == [str(n) for n in range(2, 21, 2)], err[-3000:]
    assert re.search(r"^collect press-button \(train\): episode 2/2 \(100%\)", err, re.M), err[-3000:]
