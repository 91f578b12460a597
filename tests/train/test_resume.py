"""Resume checkpoints of the training loop: an interrupted run, re-run, ends bit for bit where an
uninterrupted one does (weights, summary, per-step log); checkpoint_every is in no stage hash."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from torch import nn

from ravla.errors import RavlaError
from ravla.policy import checkpoint
from ravla.spec import TrainSpec
from ravla.train.loop import Step, train
from ravla.train.metrics import MetricsLog, read_csv
from ravla.train.resume import Resume

torch.set_num_threads(1)
X = torch.from_numpy(np.random.default_rng(0).normal(size=(64, 6)).astype(np.float32))
Y = X @ torch.arange(6, dtype=torch.float32) + 0.5


class Stop(Exception):
    """What a kill is to the loop: it stops between two steps."""


def make_step(seed: int = 3) -> Step:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(6, 16), nn.Dropout(0.2), nn.Linear(16, 1))  # dropout: torch's global RNG
    noise = np.random.default_rng(7)  # a step's own numpy generator (as fit-policy's L_irrel draws)

    def fn(ids, gen, shard):
        jitter = torch.from_numpy(noise.normal(0, 0.01, len(ids)).astype(np.float32))
        eps = torch.randn(len(ids), generator=gen) * 0.01
        pred = net(X[ids]).squeeze(1)
        loss = ((pred - Y[ids] - jitter - eps) ** 2).mean()
        return {"loss": loss, "rel": loss.detach() * 0.5}

    return Step(fn, rngs={"noise": noise}, net=net)


def stop_after(n: int):
    def progress(it, total=None, desc=""):
        for k, x in enumerate(it):
            if k == n:
                raise Stop
            yield x

    return progress


def run(tmp_path, name, spec, resume=None, progress=None):
    step = make_step()
    summary = train(
        step, spec, len(X), seed=5, progress=progress, metrics=MetricsLog(tmp_path / name, "run"), resume=resume
    )
    return step, summary


def test_an_interrupted_run_resumed_ends_with_an_uninterrupted_run_s_weights_summary_and_log(tmp_path):
    spec = TrainSpec(steps=23, batch_size=8, lr=1e-2, checkpoint_every=5)
    whole, s_whole = run(tmp_path, "whole", spec)
    res = Resume(tmp_path / ".resume" / "run.safetensors", spec.checkpoint_every)
    with pytest.raises(Stop):
        run(tmp_path, "cut", spec, res, progress=stop_after(13))  # killed during step 14: 10 steps saved
    assert checkpoint.load(res.path)["step"] == 10
    again, s_again = run(tmp_path, "cut", spec, res)
    assert s_again.pop("resumed_from") == 10
    assert s_again == s_whole
    for (k, a), (_, b) in zip(whole.state_dict().items(), again.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    log_whole, log_again = read_csv(tmp_path / "whole/logs/run.csv"), read_csv(tmp_path / "cut/logs/run.csv")
    assert log_again["step"] == [float(i) for i in range(1, 24)] and list(log_again) == list(log_whole)
    for col in ("loss", "rel", "lr", "grad_norm"):
        assert log_again[col] == log_whole[col], col
    assert all(v > 0 for v in log_again["steps_per_s"]) and len(log_again["steps_per_s"]) == 23


def slow_steps(pause: float, stop: int | None = None):
    def progress(it, total=None, desc=""):
        for k, x in enumerate(it):
            if k == stop:
                raise Stop
            time.sleep(pause)
            yield x

    return progress


def test_a_resumed_run_s_checkpoints_count_the_seconds_of_every_part(tmp_path):
    spec = TrainSpec(steps=20, batch_size=8, lr=1e-2, checkpoint_every=5)
    res = Resume(tmp_path / "r.safetensors", spec.checkpoint_every)
    with pytest.raises(Stop):
        run(tmp_path, "cut", spec, res, progress=slow_steps(0.02, stop=13))  # 10 steps saved
    first = checkpoint.load(res.path)["seconds"]
    assert first >= 10 * 0.02
    again = Resume(res.path, spec.checkpoint_every)  # a new process
    run(tmp_path, "cut", spec, again, progress=slow_steps(0.02))
    assert again.earlier_seconds == pytest.approx(first)  # what the stage adds to its own wall time
    assert checkpoint.load(res.path)["seconds"] >= first + 10 * 0.02  # and the next part adds its own
    fresh = Resume(tmp_path / "other.safetensors", spec.checkpoint_every)
    run(tmp_path, "fresh", spec, fresh)
    assert fresh.earlier_seconds == 0.0  # nothing before it


def test_a_finished_run_s_checkpoint_is_the_end_and_a_foreign_file_is_not_used(tmp_path):
    spec = TrainSpec(steps=6, batch_size=8, lr=1e-2, checkpoint_every=100)
    res = Resume(tmp_path / "r.safetensors", spec.checkpoint_every)
    first, s_first = run(tmp_path, "a", spec, res)
    assert checkpoint.load(res.path)["step"] == 6  # the last step is saved whatever checkpoint_every is
    second, s_second = run(tmp_path, "b", spec, res)
    assert s_second.pop("resumed_from") == 6 and s_second == s_first
    assert all(
        torch.equal(a, b) for a, b in zip(first.state_dict().values(), second.state_dict().values(), strict=True)
    )
    longer = TrainSpec(steps=9, batch_size=8, lr=1e-2, checkpoint_every=100)
    _, s_longer = run(tmp_path, "c", longer, res)  # another run's file (6 steps of 6) is not resumed
    assert "resumed_from" not in s_longer and s_longer["steps"] == 9


def test_checkpoint_every_is_in_no_stage_hash_and_must_be_positive(tmp_path):
    from ravla.spec import load_spec

    p = tmp_path / "spec.yaml"
    p.write_text(
        "name: r\nembodiment: {kind: ur5e}\ntasks: {train: [stack-box], held_out: [close-drawer]}\n"
        "pretrain: {steps: 10}\nfit_retriever: {steps: 10}\nfit_policy: {steps: 10}\n"
    )
    plain = load_spec(p)
    every = load_spec(
        p, ["pretrain.checkpoint_every=50", "fit_policy.checkpoint_every=5", "fit_retriever.checkpoint_every=7"]
    )
    assert every.fit_policy.checkpoint_every == 5
    for sections in (("pretrain",), ("fit_retriever",), ("seed", "fit_policy", "head")):
        assert plain.section_hash(*sections) == every.section_hash(*sections)
    assert plain.section_hash("pretrain") != load_spec(p, ["pretrain.steps=7"]).section_hash("pretrain")
    with pytest.raises(RavlaError, match=r"fit_policy\.checkpoint_every"):
        load_spec(p, ["fit_policy.checkpoint_every=0"])


def test_a_cosine_schedule_decays_the_logged_lr_to_zero_and_a_resumed_run_follows_it(tmp_path):
    spec = TrainSpec(steps=11, batch_size=8, lr=1e-2, checkpoint_every=4, schedule="cosine")
    whole, s_whole = run(tmp_path, "whole", spec)
    lr = read_csv(tmp_path / "whole/logs/run.csv")["lr"]
    assert lr[0] == pytest.approx(1e-2) and lr[5] == pytest.approx(5e-3) and lr[-1] == pytest.approx(0.0, abs=1e-12)
    assert all(a > b for a, b in zip(lr, lr[1:], strict=False))  # strictly decreasing
    res = Resume(tmp_path / ".resume" / "run.safetensors", spec.checkpoint_every)
    with pytest.raises(Stop):
        run(tmp_path, "cut", spec, res, progress=stop_after(6))  # 4 steps saved
    again, s_again = run(tmp_path, "cut", spec, res)
    assert s_again.pop("resumed_from") == 4 and s_again == s_whole
    assert read_csv(tmp_path / "cut/logs/run.csv")["lr"] == lr
    for (k, a), (_, b) in zip(whole.state_dict().items(), again.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    constant, _ = run(tmp_path, "constant", TrainSpec(steps=11, batch_size=8, lr=1e-2))
    assert read_csv(tmp_path / "constant/logs/run.csv")["lr"] == [pytest.approx(1e-2)] * 11
    pairs = zip(whole.state_dict().values(), constant.state_dict().values(), strict=True)
    assert any(not torch.equal(a, b) for a, b in pairs)


def test_ema_keeps_the_averaged_weights_and_a_resumed_run_ends_with_the_same_average(tmp_path):
    spec = TrainSpec(steps=23, batch_size=8, lr=1e-2, checkpoint_every=5, ema=0.9)
    last, _ = run(tmp_path, "last", TrainSpec(steps=23, batch_size=8, lr=1e-2))
    whole, s_whole = run(tmp_path, "whole", spec)
    # the same steps (the average does not feed back into training), other kept weights
    assert read_csv(tmp_path / "whole/logs/run.csv")["loss"] == read_csv(tmp_path / "last/logs/run.csv")["loss"]
    pairs = zip(whole.state_dict().values(), last.state_dict().values(), strict=True)
    assert any(not torch.equal(a, b) for a, b in pairs)
    res = Resume(tmp_path / ".resume" / "run.safetensors", spec.checkpoint_every)
    with pytest.raises(Stop):
        run(tmp_path, "cut", spec, res, progress=stop_after(13))
    again, s_again = run(tmp_path, "cut", spec, res)
    assert s_again.pop("resumed_from") == 10 and s_again == s_whole
    for (k, a), (_, b) in zip(whole.state_dict().items(), again.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


def test_ema_at_the_first_steps_is_the_plain_average_and_then_the_decay():
    from ravla.train.loop import Ema

    p = nn.Parameter(torch.zeros(3))
    ema = Ema([p], 0.99)
    with torch.no_grad():
        p.fill_(1.0)
    ema.update([p], 0)  # decay min(0.99, 1/10): 0.1 of the old, 0.9 of the new
    assert torch.allclose(ema.shadow[0], torch.full((3,), 0.9))
    for t in range(1, 2000):
        ema.update([p], t)
    assert torch.allclose(ema.shadow[0], torch.ones(3))
    ema.copy_to([p])
    assert torch.equal(p.detach(), ema.shadow[0])
