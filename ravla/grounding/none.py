"""``none``: no context — the head cross-attends to H_t only (the Vanilla VLA)."""

from __future__ import annotations

from ravla.grounding.base import Grounding, Memory, SegmentMemory
from ravla.registry import Options as _Options


class NoGrounding(Grounding):
    uses_context = False

    class Options(_Options):
        pass

    def layer_memories(self, obs: Memory, ctx: SegmentMemory | None, n_cross: int) -> list[Memory]:
        return [obs] * n_cross
