"""``ricl``: the RICL baseline (appendix D): context as in RAEA, plus action interpolation

    A_t = w(d)·A' + (1 − w(d))·π(V_t, L, D_ret),   w(d) = exp(−λ_w d),

d the ℓ2 distance between the query key and its nearest neighbour's key, A' that neighbour's
chunk. λ_w = 1.0 is RICL_G (generative output weighs more), 0.2 is RICL_R (appendix E).
Following the paper's footnote, training regresses π's flow towards the rearranged target
(A − w·A') / (1 − w). w is capped at ``max_weight`` so that target stays finite when d → 0 (our
choice; the paper does not say); the same cap applies at inference.
"""

from __future__ import annotations

import torch
from pydantic import Field
from torch import Tensor

from ravla.grounding.base import Grounding, GroundingOptions, Memory, SegmentMemory
from ravla.grounding.concat import all_segments


class RiclGrounding(Grounding):
    class Options(GroundingOptions):
        lambda_w: float = Field(1.0, ge=0)  # 1.0 RICL_G, 0.2 RICL_R (appendix E)
        max_weight: float = Field(0.9, gt=0, lt=1)  # cap on w(d), keeps the rearranged target finite

    def layer_memories(self, obs: Memory, ctx: SegmentMemory | None, n_cross: int) -> list[Memory]:
        mem = all_segments(obs, ctx)
        return [mem] * n_cross

    def interpolation(self, distance: Tensor) -> Tensor | None:
        w = torch.exp(-self.options.lambda_w * distance)
        return w.clamp(max=self.options.max_weight)
