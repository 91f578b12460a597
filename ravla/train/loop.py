"""The optimisation loop the training stages share: AdamW, gradient clipping, seeded batches.

A stage hands :func:`train` its step as a small module (:class:`Step`): its submodules are what is
trained, its ``forward(ids, generator, shard)`` returns the losses of one batch. Under torchrun the
loop wraps that module in DistributedDataParallel, so the forward goes through the wrapper and DDP
averages the gradients; every process draws the same global batch ids and gets its ``shard`` of
them (``ravla.distributed``). The forward runs under autocast for ``precision`` bf16 / fp16 on
fp32 weights; fp16 on CUDA scales the loss.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor, nn

from ravla import distributed
from ravla.device import autocast, grad_scaler
from ravla.distributed import Shard
from ravla.spec import TrainSpec
from ravla.train.metrics import MetricsLog
from ravla.train.resume import Resume

log = logging.getLogger(__name__)

StepFn = Callable[[np.ndarray, torch.Generator, Shard], dict[str, Tensor]]


class Step(nn.Module):
    """A stage's training step as a module: ``Step(fn, head=head, ...)`` trains the named modules'
    parameters (those that require grad; a module given as None is left out); ``forward(ids, gen,
    shard)`` is ``fn(ids, gen, shard)``. ``rngs``: numpy generators ``fn`` draws from, saved and
    restored with a resume checkpoint."""

    def __init__(self, fn: StepFn, rngs: dict[str, np.random.Generator] | None = None, **modules: nn.Module | None):
        super().__init__()
        self.fn = fn
        self.rngs = dict(rngs or {})
        for name, m in modules.items():
            if m is not None:
                self.add_module(name, m)

    def forward(self, ids: np.ndarray, gen: torch.Generator, shard: Shard) -> dict[str, Tensor]:
        return self.fn(ids, gen, shard)


def train(
    model: nn.Module | Iterable[nn.Parameter],
    spec: TrainSpec,
    n_samples: int,
    step: Callable[[np.ndarray, torch.Generator], dict[str, Tensor]] | None = None,
    *,
    seed: int,
    progress: Any = None,
    desc: str = "train",
    device: torch.device | None = None,
    precision: str = "fp32",
    metrics: MetricsLog | None = None,
    resume: Resume | None = None,
) -> dict[str, Any]:
    """Run ``spec.steps`` steps of ``model`` (a :class:`Step`); its forward returns losses with a
    ``"loss"`` to minimise. (``train(params, spec, n, step)`` with ``step(ids, gen)`` is the same in
    one process.)

    ``metrics``: where every step's row goes (``ravla.train.metrics``); ``resume``: where the resume
    checkpoints go, and the one to go on from (``ravla.train.resume``). The progress bar (a
    ``progress`` whose iterable has tqdm's ``set_postfix``) shows the running loss.

    Returns a summary: first / last loss (mean of the first and last 10 % of the steps), the
    last value of every other entry, and ``curve``: every entry averaged over windows of
    ``spec.log_every`` steps (10 when the spec has no such field), one point per window;
    ``resumed_from`` when it went on from a resume checkpoint.
    """
    if not isinstance(model, nn.Module):
        if distributed.world_size() > 1:
            raise TypeError("train(params, ..., step) runs in one process; hand train a Step module under torchrun")
        plain = cast(Callable[..., Any], step)  # train(params, ..., step): the step is given
        model = Step(lambda ids, gen, shard: plain(ids, gen), params=nn.ParameterList(list(model)))
    device = device or torch.device("cpu")
    params = [p for p in model.parameters() if p.requires_grad]
    world = distributed.world_size()
    forward, resume = _distributed(model, device, resume, desc)
    opt = torch.optim.AdamW(params, lr=spec.lr, weight_decay=spec.weight_decay)
    scaler = grad_scaler(device, precision)
    rng = np.random.default_rng(seed)  # the batch sampler: its state is part of a resume checkpoint
    gen = torch.Generator().manual_seed(seed)
    ema = Ema(params, spec.ema) if spec.ema else None
    start, history, extra = resume.restore(spec.steps, model, opt, scaler, rng, gen, ema=ema) if resume else (0, [], [])
    if metrics is not None:  # a resumed run's log starts with the steps done before
        for j in range(start):
            metrics.write({"step": j + 1, **history[j], **extra[j]})
    steps = range(start, spec.steps)
    it = progress(steps, total=len(steps), desc=desc) if progress else steps
    if hasattr(it, "unit"):  # tqdm's, and the CLI's bars and log lines: "step 30/300", "2.95 steps/s"
        it.unit = "step"
    t_last = time.perf_counter()
    try:
        for i in it:
            for group in opt.param_groups:
                group["lr"] = learning_rate(spec, i)
            ids = rng.choice(n_samples, size=min(spec.batch_size, n_samples), replace=False)
            shard = Shard.of(len(ids)) if world > 1 else Shard(0, len(ids), len(ids))
            with autocast(device, precision):
                out = forward(ids, gen, shard)
            norm = _optimise(out["loss"], opt, scaler, params, spec.grad_clip)
            if ema is not None:
                ema.update(params, i)
            now = time.perf_counter()
            history.append({k: float(v.detach()) for k, v in out.items()})
            extra.append(
                {
                    "lr": float(opt.param_groups[0]["lr"]),
                    "grad_norm": norm,
                    "steps_per_s": 1.0 / max(now - t_last, 1e-9),
                }
            )
            t_last = now
            _report(i, spec.steps, desc, history, extra, metrics, it)
            if resume and distributed.is_main() and resume.due(i + 1, spec.steps):
                resume.save(i + 1, spec.steps, model, opt, scaler, rng, gen, history, extra, ema=ema)
    finally:
        if metrics:
            metrics.close()
    if ema is not None:
        ema.copy_to(params)  # the stage keeps the averaged weights
    summary = _summary(history, int(getattr(spec, "log_every", 10)))
    if start:
        summary["resumed_from"] = start
    if world > 1:
        summary["world_size"] = world
    return summary


class Ema:
    """An exponential moving average of ``params`` (``spec.ema``), warmed up as
    min(decay, (1 + t) / (10 + t)) so that the first steps' weights do not linger."""

    def __init__(self, params: list[nn.Parameter], decay: float):
        self.decay = decay
        self.shadow = [p.detach().clone() for p in params]

    @torch.no_grad()
    def update(self, params: list[nn.Parameter], step: int) -> None:
        d = min(self.decay, (1.0 + step) / (10.0 + step))
        for s, p in zip(self.shadow, params, strict=True):
            s.mul_(d).add_(p.detach(), alpha=1.0 - d)

    @torch.no_grad()
    def copy_to(self, params: list[nn.Parameter]) -> None:
        for s, p in zip(self.shadow, params, strict=True):
            p.copy_(s)


def learning_rate(spec: TrainSpec, step: int) -> float:
    """The learning rate of (0-based) ``step`` under ``spec.schedule``."""
    if spec.schedule == "cosine" and spec.steps > 1:
        return spec.lr * 0.5 * (1.0 + math.cos(math.pi * step / (spec.steps - 1)))
    return spec.lr


def _distributed(
    model: nn.Module, device: torch.device, resume: Resume | None, desc: str
) -> tuple[nn.Module, Resume | None]:
    """What the forward goes through (DDP under torchrun), and the resume location (none under torchrun)."""
    if distributed.world_size() == 1:
        return model, resume
    from torch.nn.parallel import DistributedDataParallel

    if resume is not None:
        log.warning("%s: checkpoint_every is not used under torchrun; a killed run starts again", desc)
    return DistributedDataParallel(
        model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True
    ), None


def _report(
    i: int,
    total: int,
    desc: str,
    history: list[dict[str, float]],
    extra: list[dict[str, float]],
    metrics: MetricsLog | None,
    it: Any,
) -> None:
    """Step ``i``'s row to the metrics log, the running loss to the bar, every 10 % a log line."""
    if metrics:
        metrics.write({"step": i + 1, **history[-1], **extra[-1]})
    _postfix(it, history)
    if i % max(1, total // 10) == 0:
        log.info("%s step %d/%d: %s", desc, i, total, ", ".join(f"{k} {v:.4f}" for k, v in history[-1].items()))


def _optimise(loss: Tensor, opt: torch.optim.Optimizer, scaler: Any, params: list[nn.Parameter], clip: float) -> float:
    """One optimizer step on ``loss``; the gradients' total norm before clipping."""
    opt.zero_grad(set_to_none=True)
    if scaler is None:
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()
    else:
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        norm = torch.nn.utils.clip_grad_norm_(params, clip)
        scaler.step(opt)
        scaler.update()
    return float(norm)


def _postfix(it: Any, history: list[dict[str, float]], window: int = 10) -> None:
    """The running loss (mean of the last ``window`` steps) on a progress bar that takes a postfix."""
    if hasattr(it, "set_postfix"):
        last = history[-window:]
        it.set_postfix(loss=f"{sum(h['loss'] for h in last) / len(last):.4f}")


def _summary(history: list[dict[str, float]], log_every: int) -> dict[str, Any]:
    if not history:
        return {"steps": 0}
    tenth = max(1, len(history) // 10)
    summary: dict[str, Any] = {
        "steps": len(history),
        "loss_first": float(np.mean([h["loss"] for h in history[:tenth]])),
        "loss_last": float(np.mean([h["loss"] for h in history[-tenth:]])),
    }
    for k in history[-1]:
        if k != "loss":
            summary[f"{k}_last"] = float(np.mean([h[k] for h in history[-tenth:]]))
    if "hinge" in history[-1]:
        summary["hinge_share"] = float(np.mean([h["hinge"] for h in history]))
    summary["curve"] = curve(history, log_every)
    return summary


def curve(history: list[dict[str, float]], every: int) -> list[dict[str, float]]:
    """Per window of ``every`` steps: {"step": last step of the window (1-based), entry: mean, ...}."""
    out = []
    for s in range(0, len(history), every):
        window = history[s : s + every]
        point: dict[str, float] = {"step": s + len(window)}
        for k in window[0]:
            point[k] = round(float(np.mean([h[k] for h in window])), 6)
        out.append(point)
    return out
