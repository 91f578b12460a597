"""L_rel, L_irrel, L_adhere: the margin's hinge, its gradient, masking; the flow-time distribution."""

import torch

from ravla.grounding.pairwise import PairwiseGrounding
from ravla.policy.context import Context
from ravla.policy.flow import sample_time
from ravla.policy.head import DiTHead
from ravla.policy.losses import Batch, adherence_loss, flow_mse, head_loss
from ravla.spec import AdherenceSpec, HeadSpec

torch.set_num_threads(1)


def test_adherence_is_zero_past_the_margin_with_no_gradient():
    rel = torch.tensor(0.20, requires_grad=True)
    irrel = torch.tensor(0.25, requires_grad=True)  # gap 0.05 ≥ m = 0.01
    loss = adherence_loss(rel, irrel, 0.01)
    loss.backward()
    assert loss.item() == 0.0
    assert rel.grad.item() == 0.0 and irrel.grad.item() == 0.0


def test_adherence_penalises_a_small_gap_with_gradient():
    rel = torch.tensor(0.20, requires_grad=True)
    irrel = torch.tensor(0.205, requires_grad=True)  # gap 0.005 < m
    loss = adherence_loss(rel, irrel, 0.01)
    loss.backward()
    assert abs(loss.item() - 0.005) < 1e-6
    assert rel.grad.item() == 1.0 and irrel.grad.item() == -1.0  # pushes L_rel down, L_irrel up


def test_flow_mse_ignores_padded_steps():
    pred, target = torch.zeros(1, 4, 2), torch.zeros(1, 4, 2)
    target[0, 3] = 10.0
    mask = torch.tensor([[True, True, True, False]])
    assert flow_mse(pred, target, mask).item() == 0.0
    assert flow_mse(pred, target, torch.ones(1, 4, dtype=torch.bool)).item() > 0


def _setup():
    torch.manual_seed(0)
    head = DiTHead(HeadSpec(layers=4, hidden=32, heads=2), feature_dim=8, state_dim=3, action_dim=2)
    B, K = 4, 1
    g = torch.Generator().manual_seed(0)

    def ctx():
        return Context(
            torch.randn(B, K, 5, 8, generator=g),
            torch.randn(B, K, 3, generator=g),
            torch.randn(B, K, 16, 2, generator=g),
            torch.ones(B, K, 16, dtype=torch.bool),
            torch.ones(B, K, dtype=torch.bool),
            torch.zeros(B),
        )

    batch = Batch(
        torch.randn(B, 5, 8),
        torch.ones(B, 5, dtype=torch.bool),
        torch.randn(B, 3),
        torch.randn(B, 16, 2),
        torch.ones(B, 16, dtype=torch.bool),
    )
    return head, batch, ctx(), ctx()


def test_head_loss_total_is_rel_plus_lambda_adhere():
    head, batch, rel_ctx, rand_ctx = _setup()
    out = head_loss(
        head,
        PairwiseGrounding(),
        batch,
        rel_ctx,
        rand_ctx,
        AdherenceSpec(weight=0.1, margin=10.0),
        generator=torch.Generator().manual_seed(0),
    )
    assert set(out) == {"loss", "rel", "irrel", "adhere", "hinge"}
    assert float(out["hinge"]) == 1.0  # margin 10: the hinge is active
    assert abs(out["adhere"].item() - max(0.0, 10.0 - (out["irrel"].item() - out["rel"].item()))) < 1e-5
    assert abs(out["loss"].item() - (out["rel"].item() + 0.1 * out["adhere"].item())) < 1e-5
    out["loss"].backward()
    assert head.seg_feat[1].weight.grad.abs().sum() > 0  # the adherence term reaches the context encoders


def test_same_context_means_no_gap():
    head, batch, rel_ctx, _ = _setup()
    out = head_loss(
        head, PairwiseGrounding(), batch, rel_ctx, rel_ctx, AdherenceSpec(), generator=torch.Generator().manual_seed(0)
    )
    assert abs(out["irrel"].item() - out["rel"].item()) < 1e-6  # same F, A^(k), k, features: only context differs
    assert abs(out["adhere"].item() - 0.01) < 1e-6


def test_flow_time_is_gr00t_beta():
    k = sample_time(20000, 1.5, 1.0, torch.Generator().manual_seed(0))
    assert k.min() >= 0 and k.max() <= 1
    # u ~ Beta(1.5, 1): E[u] = 0.6, so E[k] = (0.999 − 0.6) / 0.999
    assert abs(k.mean().item() - (0.999 - 0.6) / 0.999) < 0.01
    assert (k < 0.5).float().mean() > 0.55  # weighted towards the noisy end
