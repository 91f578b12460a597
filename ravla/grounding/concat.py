"""``concat``: the RAEA baseline (appendix D).

The retrieved segments are concatenated with the query into the backbone's input sequence,
H_t = f_φ(V_t, L, D_ret) (``ravla.policy.prompt``); the head cross-attends to that H_t in every
layer and sees no segment otherwise. Its length, and the cost of the backbone and of every
cross-attention layer, grow linearly with K — the comparison figure 6 of the paper makes.

``route: head`` instead concatenates the segments' memory tokens with H_t = f_φ(V_t, L) inside the
head's cross-attention (a deviation kept for comparison; docs/model.md).
"""

from __future__ import annotations

from ravla.grounding.base import Grounding, Memory, PromptOptions, SegmentMemory, cat


def all_segments(obs: Memory, ctx: SegmentMemory | None) -> Memory:
    if ctx is None:
        return obs
    B, K, L, C = ctx.tokens.shape
    return cat(obs, ctx.tokens.reshape(B, K * L, C), ctx.mask.reshape(B, K * L))


class ConcatGrounding(Grounding):
    Options = PromptOptions
    options: PromptOptions

    @property
    def conditions_backbone(self) -> bool:
        return self.options.route == "backbone"

    def layer_memories(self, obs: Memory, ctx: SegmentMemory | None, n_cross: int) -> list[Memory]:
        mem = obs if self.conditions_backbone else all_segments(obs, ctx)
        return [mem] * n_cross
