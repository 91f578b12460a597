"""``concat``: the RAEA baseline (appendix D, as DESIGN.md §8 adapts it to the action head).

Every cross-attention layer attends to concat(H_t, all K segments): memory length, and cost,
grow linearly with K — the comparison that figure 6 of the paper makes.
"""

from __future__ import annotations

from ravla.grounding.base import Grounding, Memory, SegmentMemory, cat


def all_segments(obs: Memory, ctx: SegmentMemory | None) -> Memory:
    if ctx is None:
        return obs
    B, K, L, C = ctx.tokens.shape
    return cat(obs, ctx.tokens.reshape(B, K * L, C), ctx.mask.reshape(B, K * L))


class ConcatGrounding(Grounding):
    def layer_memories(self, obs: Memory, ctx: SegmentMemory | None, n_cross: int) -> list[Memory]:
        mem = all_segments(obs, ctx)
        return [mem] * n_cross
