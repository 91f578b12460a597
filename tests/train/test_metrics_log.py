"""The per-step metrics log: CSV values read back as written, TensorBoard scalars where it is
installed, a kept run's log carried; and the CLI's progress bar shows the running loss."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from ravla.spec import TrainSpec
from ravla.train.loop import train
from ravla.train.metrics import MetricsLog, carry_log, csv_path, read_csv

torch.set_num_threads(1)
ROWS = [{"step": i, "loss": 1.0 / i, "rel": 0.1 + 1e-9 * i, "lr": 3e-4} for i in range(1, 8)]


def test_the_csv_reads_back_every_value_exactly(tmp_path):
    log = MetricsLog(tmp_path, "ra-vla", tensorboard=False)
    for r in ROWS:
        log.write(r)
    log.close()
    got = read_csv(csv_path(tmp_path, "ra-vla"))
    assert list(got) == ["step", "loss", "rel", "lr"]
    assert got["loss"] == [r["loss"] for r in ROWS] and got["rel"] == [r["rel"] for r in ROWS]


def test_tensorboard_gets_every_step_s_scalars(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = MetricsLog(tmp_path, "pretrain")
    for r in ROWS:
        log.write(r)
    log.close()
    ea = EventAccumulator(str(tmp_path / "logs" / "tb" / "pretrain"))
    ea.Reload()
    assert set(ea.Tags()["scalars"]) == {"loss", "rel", "lr"}
    loss = ea.Scalars("loss")
    assert [e.step for e in loss] == list(range(1, 8))
    assert [e.value for e in loss] == pytest.approx([r["loss"] for r in ROWS], rel=1e-6)


def test_a_kept_run_s_log_is_carried_under_its_new_name(tmp_path):
    log = MetricsLog(tmp_path / "old", "a", tensorboard=False)
    log.write(ROWS[0])
    log.close()
    carry_log(tmp_path / "old", "a", tmp_path / "new", "b")
    assert read_csv(csv_path(tmp_path / "new", "b")) == read_csv(csv_path(tmp_path / "old", "a"))
    carry_log(tmp_path / "old", "missing", tmp_path / "new")  # nothing to carry: nothing written
    assert not csv_path(tmp_path / "new", "missing").exists()


def test_the_cli_progress_bar_shows_the_running_loss():
    import io

    from rich.console import Console

    from ravla.cli import _progress, _progress_factory

    w = nn.Parameter(torch.ones(3))
    labels = []
    with _progress(Console(file=io.StringIO(), force_terminal=True)) as progress:  # bars: on a terminal
        wrap = _progress_factory(progress)

        def watch(it, total=None, desc=""):
            bar = wrap(it, total=total, desc=desc)
            real = bar.set_postfix

            def spy(**kw):
                real(**kw)
                task = progress.tasks[-1]
                labels.append(f"{task.description} [{task.fields['postfix']}]")

            bar.set_postfix = spy
            return bar

        s = train(
            [w],
            TrainSpec(steps=20, batch_size=4),
            8,
            lambda ids, gen: {"loss": (w**2).sum()},
            seed=0,
            progress=watch,
            desc="fit-policy m",
        )
    assert len(labels) == 20 and labels[0] == "fit-policy m [loss 3.0000]"
    last10 = s["curve"][-1]["loss"]  # steps 11-20: the last window is the bar's running loss
    assert labels[-1] == f"fit-policy m [loss {last10:.4f}]"
