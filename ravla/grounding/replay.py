"""``replay``: a reference, not a learned method — the nearest retrieved segment's chunk A'_1,
executed as it is, no head (how far copying the buffer gets on each task)."""

from __future__ import annotations

from typing import Any

from torch import Tensor

from ravla.grounding.base import Grounding, Memory, SegmentMemory


class ReplayGrounding(Grounding):
    needs_head = False

    def layer_memories(self, obs: Memory, ctx: SegmentMemory | None, n_cross: int) -> list[Memory]:
        return [obs] * n_cross

    def output(self, pi: Tensor, ctx: Any) -> Tensor:
        return pi if ctx is None else ctx.chunks[:, 0].clone()
