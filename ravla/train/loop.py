"""The optimisation loop the training stages share: AdamW, gradient clipping, seeded batches."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ravla.spec import TrainSpec

log = logging.getLogger(__name__)


def train(params: Iterable[torch.nn.Parameter], spec: TrainSpec, n_samples: int,
          step: Callable[[np.ndarray, torch.Generator], dict[str, Tensor]], *, seed: int, progress: Any = None,
          desc: str = "train") -> dict[str, Any]:
    """Run ``spec.steps`` steps; ``step(batch_ids, generator)`` returns losses with a ``"loss"`` to minimise.

    Returns a summary: first / last loss (mean of the first and last 10 % of the steps), the
    last value of every other entry, and ``curve``: every entry averaged over windows of
    ``spec.log_every`` steps (10 when the spec has no such field), one point per window.
    """
    params = [p for p in params if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=spec.lr, weight_decay=spec.weight_decay)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    history: list[dict[str, float]] = []
    steps = range(spec.steps)
    it = progress(steps, total=spec.steps, desc=desc) if progress else steps
    for i in it:
        ids = rng.choice(n_samples, size=min(spec.batch_size, n_samples), replace=False)
        out = step(ids, gen)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, spec.grad_clip)
        opt.step()
        history.append({k: float(v.detach()) for k, v in out.items()})
        if i % max(1, spec.steps // 10) == 0:
            log.info("%s step %d/%d: %s", desc, i, spec.steps,
                     ", ".join(f"{k} {v:.4f}" for k, v in history[-1].items()))
    if not history:
        return {"steps": 0}
    tenth = max(1, len(history) // 10)
    summary: dict[str, Any] = {"steps": len(history),
                               "loss_first": float(np.mean([h["loss"] for h in history[:tenth]])),
                               "loss_last": float(np.mean([h["loss"] for h in history[-tenth:]]))}
    for k in history[-1]:
        if k != "loss":
            summary[f"{k}_last"] = float(np.mean([h[k] for h in history[-tenth:]]))
    if "hinge" in history[-1]:
        summary["hinge_share"] = float(np.mean([h["hinge"] for h in history]))
    summary["curve"] = curve(history, int(getattr(spec, "log_every", 10)))
    return summary


def curve(history: list[dict[str, float]], every: int) -> list[dict[str, float]]:
    """Per window of ``every`` steps: {"step": last step of the window (1-based), entry: mean, ...}."""
    out = []
    for s in range(0, len(history), every):
        window = history[s:s + every]
        point = {"step": s + len(window)}
        for k in window[0]:
            point[k] = round(float(np.mean([h[k] for h in window])), 6)
        out.append(point)
    return out
