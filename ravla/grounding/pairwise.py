"""``pairwise``: RA-VLA's grounding (sec. 3.1, appendix B).

Cross-attention layer l attends to concat(H_t, H_ret^(a_l)): one segment per layer, so the memory
length — and the cost of every layer — does not depend on K. The assignment puts the most
relevant segment (rank 1) in the highest layers.

For 8 cross-attention layers and K ≤ 8 the assignment is appendix B's table, verbatim. Every
other case follows the rule that reproduces that table exactly: each of the K' = min(K, n)
segments gets ⌊n / K'⌋ layers, the n mod K' left over go one each to the most relevant segments,
and layers are filled from the lowest with the least relevant first. So for K > n only the n most
relevant segments reach attention (all K still enter the informed prior).
"""

from __future__ import annotations

from ravla.grounding.base import Grounding, Memory, SegmentMemory, cat

# Appendix B, table "Segment assignment patterns": 1-based ranks, lowest cross-attention layer first.
ASSIGNMENT: dict[int, list[int]] = {
    1: [1, 1, 1, 1, 1, 1, 1, 1],
    2: [2, 2, 2, 2, 1, 1, 1, 1],
    3: [3, 3, 2, 2, 2, 1, 1, 1],
    4: [4, 4, 3, 3, 2, 2, 1, 1],
    5: [5, 4, 3, 3, 2, 2, 1, 1],
    6: [6, 5, 4, 3, 2, 2, 1, 1],
    7: [7, 6, 5, 4, 3, 2, 1, 1],
    8: [8, 7, 6, 5, 4, 3, 2, 1],
}


def assignment_rule(k: int, n_cross: int) -> list[int]:
    """The general rule (see module docstring): 1-based ranks per layer, lowest layer first."""
    kk = min(k, n_cross)
    base, extra = divmod(n_cross, kk)
    counts = {r: base + (1 if r <= extra else 0) for r in range(1, kk + 1)}
    out: list[int] = []
    for r in range(kk, 0, -1):
        out.extend([r] * counts[r])
    return out


def assignment(k: int, n_cross: int = 8) -> list[int]:
    """Which retrieved segment (1-based rank) each cross-attention layer attends to."""
    if n_cross == 8 and k in ASSIGNMENT:
        return list(ASSIGNMENT[k])
    return assignment_rule(k, n_cross)


class PairwiseGrounding(Grounding):
    default_prior = "retrieved-mean"  # RA-VLA's informed prior (sec. 3.3, remark)

    def layer_memories(self, obs: Memory, ctx: SegmentMemory | None, n_cross: int) -> list[Memory]:
        if ctx is None:
            return [obs] * n_cross
        ranks = assignment(ctx.k, n_cross)
        per_rank = {r: cat(obs, ctx.tokens[:, r - 1], ctx.mask[:, r - 1]) for r in set(ranks)}
        return [per_rank[r] for r in ranks]
