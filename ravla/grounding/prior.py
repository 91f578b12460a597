"""A^(0), where flow matching starts (sec. 3.3, remark): the method's ``prior``.

``gaussian``: ε ~ N(0, I), the conventional start (every baseline). ``retrieved-mean``: RA-VLA's
informed prior — "we instead initialize A^(0) with the empirical mean action chunk of the retrieved
expert segments" — in training and at inference alike, with no noise unless the method's
``prior.noise`` asks for some in training. ``Grounding.initial`` draws A^(0) through
:func:`initial`; a scheme without context (``uses_context`` False) always starts from ε.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


def retrieved_mean(ctx: Any) -> Tensor | None:
    """Mean chunk of the retrieved segments (B, h, A); None without context.

    Per step over the segments whose step is real: a missing segment and the padding past a
    segment's episode end stay out of the mean; a step that no segment has keeps the first
    valid segment's padding (its last action held).
    """
    if ctx is None or ctx.k == 0:
        return None
    w = (ctx.chunk_mask & ctx.valid[..., None]).float()[..., None]  # (B, K, h, 1)
    n = w.sum(1)  # (B, h, 1)
    mean = (ctx.chunks * w).sum(1) / n.clamp_min(1.0)
    first = ctx.valid.float().argmax(1)  # (B,) first valid segment
    held = ctx.chunks[torch.arange(ctx.chunks.shape[0]), first]  # (B, h, A)
    return torch.where(n > 0, mean, held)


def initial(eps: Tensor, ctx: Any, prior: Any, *, train: bool, uses_context: bool = True) -> Tensor:
    """A^(0) (B, h, A) of ``prior`` (a ``PriorSpec``) from ε (B, h, A), the head's draw: the
    retrieved mean (+ prior.noise·ε in training) when the prior is ``retrieved-mean`` and there is
    context, else ε."""
    mean = retrieved_mean(ctx) if (prior.kind == "retrieved-mean" and uses_context) else None
    if mean is None:
        return eps
    return mean + prior.noise * eps if (train and prior.noise > 0) else mean.clone()
