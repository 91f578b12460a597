"""K retrieved segments on a head with fewer cross-attention layers than K (pairwise grounding).

The DiT cross-attends in blocks 0, 2, …, so a 4-block head has 2 cross layers; pairwise grounding
gives each layer one segment (appendix B's rule), so with K = 4 or 8 only segments 1 and 2 (the
two most relevant) reach attention, and the rest enter only the informed prior A^(0). The spec
says so in a warning naming the fields."""

import logging

import torch

from ravla.grounding.pairwise import PairwiseGrounding, assignment
from ravla.policy.context import Context
from ravla.policy.head import DiTHead
from ravla.spec import HeadSpec, PriorSpec, load_spec

B, T, D, S, H, A = 3, 5, 8, 3, 16, 2


def _ctx(k: int, g: torch.Generator) -> Context:
    return Context(
        torch.randn(B, k, T, D, generator=g),
        torch.randn(B, k, S, generator=g),
        torch.randn(B, k, H, A, generator=g),
        torch.ones(B, k, H, dtype=torch.bool),
        torch.ones(B, k, dtype=torch.bool),
        torch.zeros(B),
    )


def _with_segments_replaced(ctx: Context, ranks: list[int], g: torch.Generator) -> Context:
    """ctx with the segments of the given 1-based ranks redrawn (features, state and chunk)."""
    f, s, c = ctx.features.clone(), ctx.states.clone(), ctx.chunks.clone()
    for r in ranks:
        f[:, r - 1] = torch.randn(B, T, D, generator=g)
        s[:, r - 1] = torch.randn(B, S, generator=g)
        c[:, r - 1] = torch.randn(B, H, A, generator=g)
    return Context(f, s, c, ctx.chunk_mask, ctx.valid, ctx.distance)


def _velocity(head: DiTHead, ctx: Context, g: torch.Generator) -> torch.Tensor:
    torch.manual_seed(0)
    x, k = torch.randn(B, H, A), torch.full((B,), 0.3)
    state, features = torch.randn(B, S), torch.randn(B, T, D)
    return head(x, k, state, features, torch.ones(B, T, dtype=torch.bool), ctx, PairwiseGrounding())


def test_a_4_block_head_attends_to_the_two_most_relevant_of_k_4_or_8():
    torch.manual_seed(0)
    head = DiTHead(HeadSpec(layers=4, hidden=16, heads=2), feature_dim=D, state_dim=S, action_dim=A).eval()
    assert head.dit.n_cross == 2
    g = torch.Generator().manual_seed(1)
    for k in (4, 8):
        assert assignment(k, 2) == [2, 1]  # lower cross layer: segment 2, upper: segment 1
        ctx = _ctx(k, g)
        out = _velocity(head, ctx, g)
        # segments 3 … K never reach attention: redrawing them leaves the velocity as it was
        unseen = _with_segments_replaced(ctx, list(range(3, k + 1)), g)
        assert torch.equal(_velocity(head, unseen, g), out), k
        # segments 1 and 2 do reach it
        for r in (1, 2):
            assert not torch.allclose(_velocity(head, _with_segments_replaced(ctx, [r], g), g), out), (k, r)
        # but every one of the K enters the informed prior: A^(0) is the mean of all K chunks
        a0 = head.initial(B, ctx, PairwiseGrounding(), PriorSpec(kind="retrieved-mean"), train=False)
        assert torch.allclose(a0, ctx.chunks.mean(dim=1), atol=1e-6)
        a0_unseen = head.initial(B, unseen, PairwiseGrounding(), PriorSpec(kind="retrieved-mean"), train=False)
        assert not torch.allclose(a0_unseen, a0)


def test_an_8_cross_layer_head_attends_to_each_of_k_8():
    torch.manual_seed(0)
    head = DiTHead(HeadSpec(layers=16, hidden=16, heads=2), feature_dim=D, state_dim=S, action_dim=A).eval()
    assert head.dit.n_cross == 8
    g = torch.Generator().manual_seed(2)
    ctx = _ctx(8, g)
    out = _velocity(head, ctx, g)
    for r in range(1, 9):
        assert not torch.allclose(_velocity(head, _with_segments_replaced(ctx, [r], g), g), out), r


def _spec(tmp_path, layers: int, k: int, name: str):
    path = tmp_path / "spec.yaml"
    path.write_text(
        f"name: t\nembodiment: {{kind: ur5e}}\nhead: {{layers: {layers}}}\n"
        f"methods: [{{name: {name}, grounding: {{kind: pairwise, k: {k}}}}}]\n"
    )
    return load_spec(path)


def test_the_spec_warns_when_k_exceeds_the_cross_layers(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="ravla.spec"):
        _spec(tmp_path, 4, 4, "k4-on-4-blocks")
    lines = [r.getMessage() for r in caplog.records if "grounding.k" in r.getMessage()]
    assert len(lines) == 1 and "\n" not in lines[0]
    assert "methods[0].grounding.k (4)" in lines[0] and "head.layers (4)" in lines[0]
    assert "only the 2 most relevant" in lines[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="ravla.spec"):
        _spec(tmp_path, 16, 8, "k8-on-16-blocks")  # the paper's head: a layer per segment
        _spec(tmp_path, 4, 2, "k2-on-4-blocks")
    assert not [r for r in caplog.records if "grounding.k" in r.getMessage()]
