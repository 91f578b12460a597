"""``ricl``: the RICL baseline (appendix D): context through the backbone as in RAEA, plus action
interpolation

    A_t = w(d)·A' + (1 − w(d))·π(V_t, L, D_ret),   w(d) = exp(−λ_w d),

d the ℓ2 distance between the query key and its nearest neighbour's key, A' that neighbour's
chunk. λ_w = 1.0 is RICL_G ("prioritizes the VLA's generative output"), 0.2 is RICL_R ("assigns
higher weight to the retrieved expert action"; appendix E).

The scale of d: the retriever's keys are unit-norm, so the raw ℓ2 distance to a nearest neighbour
is ≈ 0.05 and w ≈ 0.95 for both λ_w — the two variants would be one. With ``distance_scale:
nn-median`` (the default) d is measured in units of the median nearest-neighbour distance of the
training samples (to a segment of *another* demonstration, as fit-policy retrieves them), fitted in
fit-policy and saved with the method: a typical query has d ≈ 1, so RICL_G's w ≈ e^−1 = 0.37 and
RICL_R's ≈ e^−0.2 = 0.82, on either side of 0.5 as the paper describes; a query far from every
demonstration gets less of the expert's chunk. ``none`` keeps the raw distance (docs/model.md).

Training regresses π's flow towards the rearranged target (A − w·A') / (1 − w) (the paper's
footnote). w is capped at ``max_weight`` so that target stays finite when d → 0 (our choice; the
paper does not say); the same cap applies at inference, and the evaluation reports how often it binds.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field
from torch import Tensor

from ravla.grounding.base import Grounding, Memory, PromptOptions, SegmentMemory
from ravla.grounding.concat import all_segments


class RiclGrounding(Grounding):
    class Options(PromptOptions):
        lambda_w: float = Field(1.0, ge=0)  # 1.0 RICL_G, 0.2 RICL_R (appendix E)
        # cap on w(d), keeps the rearranged target finite (≤ 20× the residual at 0.95)
        max_weight: float = Field(0.95, gt=0, lt=1)
        distance_scale: Literal["nn-median", "none"] = "nn-median"  # see the module docstring

    options: RiclGrounding.Options

    def __init__(self, options: RiclGrounding.Options | None = None, **kw: object):
        super().__init__(options, **kw)
        self.scale = 1.0  # d is divided by this; fitted on the train buffer (nn-median)

    @property
    def conditions_backbone(self) -> bool:
        return self.options.route == "backbone"

    def layer_memories(self, obs: Memory, ctx: SegmentMemory | None, n_cross: int) -> list[Memory]:
        mem = obs if self.conditions_backbone else all_segments(obs, ctx)
        return [mem] * n_cross

    def fit(self, distance: Tensor) -> None:
        d = distance[torch.isfinite(distance)].double()
        median = float(torch.quantile(d, 0.5)) if len(d) else 0.0  # the mean of the middle two, as numpy's
        if self.options.distance_scale == "nn-median" and median > 0:
            self.scale = median

    def state(self) -> dict[str, float]:
        return {"distance_scale": self.scale}

    def load_state(self, state: dict[str, float]) -> None:
        self.scale = float(state.get("distance_scale", 1.0))

    def raw_weight(self, distance: Tensor) -> Tensor:
        """w(d) before the cap, (B,)."""
        return torch.exp(-self.options.lambda_w * distance / self.scale)

    def interpolation(self, distance: Tensor) -> Tensor | None:
        return self.raw_weight(distance).clamp(max=self.options.max_weight)
