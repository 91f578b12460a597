"""The grounding scheme owns what the head used to decide for it (issue 17 item 3): A^(0) from the
method's prior (``initial``, ``prior_spec``), what the backbone reads (``backbone_input``), the blend
and the training target (``output`` / ``target``); and a trainable retriever owns its loss."""

from __future__ import annotations

import pytest
import torch

from ravla.backbones.base import TokenBatch
from ravla.grounding.concat import ConcatGrounding
from ravla.grounding.none import NoGrounding
from ravla.grounding.pairwise import PairwiseGrounding
from ravla.grounding.prior import retrieved_mean
from ravla.grounding.replay import ReplayGrounding
from ravla.grounding.ricl import RiclGrounding
from ravla.policy.context import Context
from ravla.policy.head import DiTHead
from ravla.retrievers.action_aware import ActionAwareRetriever
from ravla.retrievers.alignment import info_nce
from ravla.retrievers.visual import VisualRetriever
from ravla.spec import HeadSpec, PriorSpec

torch.set_num_threads(1)
B, K, T, D, S, H, A = 3, 2, 4, 8, 3, 16, 2


def context(seed: int = 0) -> Context:
    g = torch.Generator().manual_seed(seed)
    return Context(
        torch.randn(B, K, T, D, generator=g),
        torch.randn(B, K, S, generator=g),
        torch.randn(B, K, H, A, generator=g),
        torch.ones(B, K, H, dtype=torch.bool),
        torch.ones(B, K, dtype=torch.bool),
        torch.rand(B, generator=g),
    )


@pytest.mark.parametrize(
    ("grounding", "kind"),
    [
        (PairwiseGrounding(), "retrieved-mean"),
        (NoGrounding(), "gaussian"),
        (ConcatGrounding(), "gaussian"),
        (RiclGrounding(), "gaussian"),
        (ReplayGrounding(), "gaussian"),
    ],
)
def test_the_default_prior_is_the_informed_one_for_pairwise_only(grounding, kind):
    assert grounding.prior_spec() == PriorSpec(kind=kind, noise=0.0)
    mine = PriorSpec(kind="gaussian" if kind == "retrieved-mean" else "retrieved-mean")
    assert grounding.prior_spec(mine) is mine  # the method's own prior wins


def test_initial_draws_a0_from_the_prior():
    ctx, eps = context(), torch.randn(B, H, A, generator=torch.Generator().manual_seed(1))
    g = PairwiseGrounding()
    assert torch.equal(g.initial(eps, ctx, train=True), retrieved_mean(ctx))  # default: the retrieved mean, no noise
    assert torch.equal(g.initial(eps, ctx, PriorSpec(kind="gaussian"), train=False), eps)
    assert torch.equal(g.initial(eps, None, train=False), eps)  # nothing retrieved: ε
    noisy = PriorSpec(kind="retrieved-mean", noise=0.3)
    assert torch.allclose(g.initial(eps, ctx, noisy, train=True), retrieved_mean(ctx) + 0.3 * eps)
    assert torch.equal(g.initial(eps, ctx, noisy, train=False), retrieved_mean(ctx))  # noise in training only
    # a scheme that never sees context starts from ε whatever the prior
    assert torch.equal(NoGrounding().initial(eps, ctx, PriorSpec(kind="retrieved-mean"), train=False), eps)


class ZeroStart(PairwiseGrounding):
    """A scheme with its own A^(0): the head must start from it."""

    def initial(self, eps, ctx, prior=None, *, train):
        return torch.zeros_like(eps)


def test_the_head_starts_from_the_schemes_initial():
    head = DiTHead(HeadSpec(layers=2, hidden=16, heads=2), feature_dim=D, state_dim=S, action_dim=A).eval()
    features, state, ctx = torch.randn(B, T, D), torch.randn(B, S), context()
    traj = []
    head.sample(features, None, state, ctx, ZeroStart(), trajectory=traj)
    assert torch.equal(traj[0], torch.zeros(B, H, A))
    traj = []
    head.sample(features, None, state, ctx, PairwiseGrounding(), trajectory=traj)
    assert torch.equal(traj[0], retrieved_mean(ctx))


def prompt(query, ctx):  # stands in for the prompt encoder: appends one token per segment
    extra = ctx.states.new_ones(B, K, query.tokens.shape[-1])
    return TokenBatch(
        torch.cat([query.tokens, extra], 1),
        torch.cat([query.mask, torch.ones(B, K, dtype=torch.bool)], 1),
        torch.cat([query.is_text, torch.zeros(K, dtype=torch.bool)]),
    )


def test_backbone_input_is_the_prompt_only_for_schemes_that_condition_the_backbone():
    query, ctx = (
        TokenBatch(torch.randn(B, 5, 6), torch.ones(B, 5, dtype=torch.bool), torch.zeros(5, dtype=torch.bool)),
        context(),
    )
    raea, ricl = ConcatGrounding(), RiclGrounding()
    assert raea.backbone_input(query, ctx, prompt).tokens.shape == (B, 5 + K, 6)
    assert ricl.backbone_input(query, ctx, prompt).tokens.shape == (B, 5 + K, 6)
    for g, c, p in (
        (PairwiseGrounding(), ctx, prompt),
        (NoGrounding(), ctx, prompt),
        (ConcatGrounding(ConcatGrounding.Options(route="head")), ctx, prompt),
        (raea, None, prompt),
        (raea, ctx, None),
    ):
        assert g.backbone_input(query, c, p) is query


def test_ricl_blends_through_the_base_hooks_and_the_others_do_not():
    ctx, pi = context(), torch.randn(B, H, A)
    g = RiclGrounding(RiclGrounding.Options(lambda_w=0.2))
    w = g.weight(ctx)
    assert torch.allclose(g.output(pi, ctx), w * ctx.chunks[:, 0] + (1 - w) * pi)
    assert torch.allclose(g.output(g.target(pi, ctx), ctx), pi, atol=1e-5)
    for other in (PairwiseGrounding(), ConcatGrounding(), NoGrounding()):
        assert other.weight(ctx) is None and other.output(pi, ctx) is pi and other.target(pi, ctx) is pi
    assert torch.equal(ReplayGrounding().output(pi, ctx), ctx.chunks[:, 0])


def test_a_trainable_retriever_owns_its_loss():
    g = torch.Generator().manual_seed(0)
    za = torch.nn.functional.normalize(torch.randn(6, 16, generator=g), dim=-1)
    zb = torch.nn.functional.normalize(za + 0.3 * torch.randn(6, 16, generator=g), dim=-1)
    r = ActionAwareRetriever(ActionAwareRetriever.Options(hidden=16, heads=2, intermediate=32, tau=0.05), token_dim=8)
    assert torch.equal(r.alignment_loss(za, zb), info_nce(za, zb, 0.05))
    assert not torch.allclose(r.alignment_loss(za, zb), info_nce(za, zb, 0.01))
    default = ActionAwareRetriever(ActionAwareRetriever.Options(hidden=16, heads=2, intermediate=32), token_dim=8)
    assert torch.equal(default.alignment_loss(za, zb), info_nce(za, zb, 0.01))  # appendix E's τ
    # the base's default, for a trainable retriever that brings no loss of its own: InfoNCE at τ = 0.01
    assert torch.equal(
        VisualRetriever(VisualRetriever.Options(), token_dim=8).alignment_loss(za, zb), info_nce(za, zb, 0.01)
    )
