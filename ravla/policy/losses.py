"""Training objective of the action head (sec. 3.3).

    L_rel    = ‖F − g(H_t, H_ret,  s_t, A^(k), k)‖²
    L_irrel  = ‖F − g(H_t, H_rand, s_t, A^(k), k)‖²    (same F, A^(k), k and H_t: features reused)
    L_adhere = max(0, m − (L_irrel − L_rel))
    L        = L_rel + λ·L_adhere                         m = 0.01, λ = 0.1 (appendix E)

Squared errors are averaged over the valid (unpadded) steps of the target chunk. Where the hinge
is taken is the method's ``adherence.hinge``: ``batch`` (the default) takes it once, on the batch
means L_rel and L_irrel; ``sample`` takes it per sample, on that sample's own errors l_rel_i and
l_irrel_i, and averages: L_adhere = mean_i max(0, m − (l_irrel_i − l_rel_i)). The two differ when
some samples miss the margin and others clear it by more: the batch hinge can then be 0 while
samples still violate it. With adherence, ``hinge`` is the share of the batch whose hinge is
active (the margin is not met and L_adhere pushes): 1.0 or 0.0 for ``batch``, the share of
samples for ``sample``; its mean over steps is the share that the fit-policy manifest and the
report show. For a blending scheme (RICL) ``executed`` is the error of
the executed chunk's flow, (1 − w)·(F̂ − F): logged only, not optimised.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ravla.distributed import Shard
from ravla.grounding.base import Grounding
from ravla.policy.context import Context
from ravla.policy.flow import interpolate, sample_time
from ravla.spec import AdherenceSpec, PriorSpec

if TYPE_CHECKING:
    from ravla.policy.head import DiTHead


def flow_mse(pred: Tensor, target: Tensor, mask: Tensor, shard: Shard | None = None) -> Tensor:
    """pred, target (B, h, A), mask (B, h) bool → scalar mean over valid steps and dimensions
    (of the global batch, when ``shard`` is this process's part of one)."""
    w = mask.to(pred.dtype)[..., None]
    num, den = ((pred - target) ** 2 * w).sum(), w.sum() * pred.shape[-1]
    if shard is not None:
        num, den = shard.sum(num), shard.sum(den)
    return num / den.clamp_min(1.0)


def sample_mse(pred: Tensor, target: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """pred, target (B, h, A), mask (B, h) bool → (B,) each sample's mean over its valid steps and
    dimensions, and (B,) bool: the samples that have a valid step."""
    w = mask.to(pred.dtype)[..., None]
    num, den = ((pred - target) ** 2 * w).sum(dim=(1, 2)), w.sum(dim=(1, 2)) * pred.shape[-1]
    return num / den.clamp_min(1.0), den > 0


def adherence_loss(l_rel: Tensor, l_irrel: Tensor, margin: float) -> Tensor:
    """max(0, m − (L_irrel − L_rel)), elementwise (a scalar for the batch hinge, (B,) per sample)."""
    return torch.clamp(margin - (l_irrel - l_rel), min=0.0)


def sample_adherence(
    pred_rel: Tensor, pred_irrel: Tensor, flow: Tensor, mask: Tensor, margin: float, shard: Shard | None = None
) -> tuple[Tensor, Tensor]:
    """The per-sample hinge: (mean_i max(0, m − (l_irrel_i − l_rel_i)), share of samples with an
    active hinge), over the samples with a valid step (of the global batch, with ``shard``)."""
    rel, valid = sample_mse(pred_rel, flow, mask)
    irrel, _ = sample_mse(pred_irrel, flow, mask)
    w = valid.to(rel.dtype)
    per = adherence_loss(rel, irrel, margin) * w
    num, active, den = per.sum(), ((per > 0).to(rel.dtype) * w).sum(), w.sum()
    if shard is not None:
        num, active, den = shard.sum(num), shard.sum(active), shard.sum(den)
    return num / den.clamp_min(1.0), (active / den.clamp_min(1.0)).detach()


@dataclass
class Batch:
    """A training batch in normalised units."""

    features: Tensor  # (B, T, D) H_t
    mask: Tensor  # (B, T) bool
    state: Tensor  # (B, S) s_t
    actions: Tensor  # (B, h, A) target chunk
    action_mask: Tensor  # (B, h) bool
    # H_t under the random context, where H_t depends on the context (backbone-conditioned schemes)
    features_irrel: Tensor | None = None  # (B, T', D)
    mask_irrel: Tensor | None = None  # (B, T') bool


def head_loss(
    head: DiTHead,
    grounding: Grounding,
    batch: Batch,
    ctx: Context | None,
    rand_ctx: Context | None = None,
    adherence: AdherenceSpec | None = None,
    generator: torch.Generator | None = None,
    prior: PriorSpec | None = None,
    shard: Shard | None = None,
) -> dict[str, Tensor]:
    """{"loss", "rel", and with adherence "irrel", "adhere", "hinge"}; ``loss`` is what to minimise.

    ``shard``: the batch is this process's rows of a global batch (torchrun); random draws and
    the losses are then those of the global batch (``ravla.distributed``)."""
    B = batch.actions.shape[0]
    target = grounding.target(batch.actions, ctx)  # RICL: (A − w·A'_1) / (1 − w); A for the others
    rows = {"rows": shard} if shard is not None and shard.world > 1 else {}  # a head of one process need not take it
    a0 = head.initial(B, ctx, grounding, prior, train=True, generator=generator, **rows)
    k = sample_time(B, head.spec.beta_alpha, head.spec.beta_beta, generator, **rows).to(target.device)
    x = interpolate(a0, target, k)
    flow = target - a0  # F = A − A^(0)
    if adherence is None or rand_ctx is None or not grounding.uses_context:
        pred = head(x, k, batch.state, batch.features, batch.mask, ctx, grounding)
        rel = flow_mse(pred, flow, batch.action_mask, shard)
        return {"loss": rel, "rel": rel.detach(), **_executed(pred, flow, batch.action_mask, ctx, grounding, shard)}
    if ctx is None:
        raise ValueError("the adherence loss compares the retrieved context with a random one: pass ctx")
    # one forward for both contexts: A^(k), k and F are shared, and so is H_t unless the context
    # reaches the backbone (then the batch carries H_t under the random context too)
    f_irrel, m_irrel = batch.features, batch.mask
    if batch.features_irrel is not None:
        assert batch.mask_irrel is not None, "a batch with features_irrel carries their mask_irrel"
        f_irrel, m_irrel = batch.features_irrel, batch.mask_irrel
    pred = head(
        torch.cat([x, x]),
        torch.cat([k, k]),
        torch.cat([batch.state, batch.state]),
        torch.cat([batch.features, f_irrel]),
        torch.cat([batch.mask, m_irrel]),
        ctx.cat(rand_ctx),
        grounding,
    )
    rel = flow_mse(pred[:B], flow, batch.action_mask, shard)
    irrel = flow_mse(pred[B:], flow, batch.action_mask, shard)
    if adherence.hinge == "sample":
        adhere, hinge = sample_adherence(pred[:B], pred[B:], flow, batch.action_mask, adherence.margin, shard)
    else:
        adhere = adherence_loss(rel, irrel, adherence.margin)
        hinge = (adhere > 0).float().detach()
    return {
        "loss": rel + adherence.weight * adhere,
        "rel": rel.detach(),
        "irrel": irrel.detach(),
        "adhere": adhere.detach(),
        "hinge": hinge,
        **_executed(pred[:B], flow, batch.action_mask, ctx, grounding, shard),
    }


def _executed(
    pred: Tensor, flow: Tensor, mask: Tensor, ctx: Context | None, grounding: Grounding, shard: Shard | None = None
) -> dict[str, Tensor]:
    """For a blending scheme (RICL): the error of the *executed* chunk's flow, (1 − w)·(F̂ − F), whose
    scale does not depend on w; π's own error is amplified by 1 / (1 − w) in the rearranged target."""
    w = grounding.weight(ctx)
    if w is None:
        return {}
    return {"executed": flow_mse((1 - w) * pred.detach(), (1 - w) * flow, mask, shard)}
