"""Behaviour the rest of the suite does not pin down: each pairwise layer attends with its own
segment's mask, and RICL does not blend toward a nearest segment that is missing."""

import torch

from ravla.grounding.base import Memory, SegmentMemory
from ravla.grounding.pairwise import PairwiseGrounding, assignment
from ravla.grounding.ricl import RiclGrounding
from ravla.policy.context import Context

B, T, LS, C = 3, 5, 4, 8


def test_each_pairwise_layer_attends_with_its_own_segments_mask():
    K, n_cross = 3, 8
    obs = Memory(torch.randn(B, T, C), torch.ones(B, T, dtype=torch.bool))
    # every rank a different mask: rank r masks its first r tokens, so a layer given another rank's
    # mask (the first segment's, say) shows it
    mask = torch.ones(B, K, LS, dtype=torch.bool)
    for r in range(K):
        mask[:, r, : r + 1] = False
    tokens = torch.randn(B, K, LS, C)
    layers = PairwiseGrounding(PairwiseGrounding.Options(k=K)).layer_memories(obs, SegmentMemory(tokens, mask), n_cross)
    ranks = assignment(K, n_cross)
    assert len(layers) == n_cross and len(set(ranks)) == K
    for mem, r in zip(layers, ranks, strict=True):
        assert mem.length == T + LS
        assert torch.equal(mem.mask[:, :T], obs.mask)
        assert torch.equal(mem.mask[:, T:], mask[:, r - 1]), f"layer of rank {r} attends with another rank's mask"
        assert torch.equal(mem.tokens[:, T:], tokens[:, r - 1])


def context(valid_first: list[bool], h: int = 6, A: int = 2) -> Context:
    K = 2
    valid = torch.ones(B, K, dtype=torch.bool)
    valid[:, 0] = torch.tensor(valid_first)
    return Context(
        features=torch.zeros(B, K, T, C),
        states=torch.zeros(B, K, 3),
        chunks=torch.full((B, K, h, A), 5.0),
        chunk_mask=torch.ones(B, K, h, dtype=torch.bool),
        valid=valid,
        distance=torch.full((B,), 0.05),
    )


def test_ricl_executes_the_heads_chunk_where_the_nearest_segment_is_missing():
    g = RiclGrounding(RiclGrounding.Options(lambda_w=0.2))
    g.fit(torch.full((64,), 0.05))
    ctx = context([True, False, True])
    w = g.weight(ctx)[:, 0, 0]
    assert w[0] > 0.3 and w[2] > 0.3  # blended toward the retrieved chunk where there is one
    assert w[1] == 0  # none where the nearest segment is missing
    pi = torch.randn(B, 6, 2)
    out = g.output(pi, ctx)
    assert torch.equal(out[1], pi[1])
    assert not torch.allclose(out[0], pi[0])
    actions = torch.randn(B, 6, 2)
    assert torch.allclose(g.output(g.target(actions, ctx), ctx), actions, atol=1e-5)
    assert torch.equal(g.target(actions, ctx)[1], actions[1])
