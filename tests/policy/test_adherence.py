"""The contextual adherence loss is observable: the share of steps with an active hinge, as the train
loop logs it, on a toy problem where the context holds the answer."""

import numpy as np
import torch
from torch import nn

from ravla.grounding.pairwise import PairwiseGrounding
from ravla.policy.context import Context
from ravla.policy.losses import Batch, head_loss
from ravla.spec import AdherenceSpec, FitPolicySpec, HeadSpec, PriorSpec
from ravla.train.loop import train

N, H, A = 64, 16, 2


class ToyHead(nn.Module):
    """Predicts the flow either from the context's first chunk (copy) or from nothing (ignore)."""

    def __init__(self, copy: bool):
        super().__init__()
        self.copy, self.spec = copy, HeadSpec(layers=2, hidden=8, heads=1)
        self.bias = nn.Parameter(torch.zeros(A))
        self.horizon, self.action_dim = H, A

    def initial(self, batch, ctx, grounding, prior=None, *, train, generator=None):
        return torch.randn(batch, H, A, generator=generator)

    def forward(self, x, k, state, features, mask, ctx, grounding):  # x (B, h, A) → F̂ (B, h, A)
        if self.copy:  # the velocity that ends at the context's chunk: (A' − A^(k)) / (1 − k)
            return (ctx.chunks[:, 0] - x) / (1 - k)[:, None, None].clamp_min(1e-3) + 0 * self.bias
        return torch.zeros_like(x) + self.bias


def toy():
    g = torch.Generator().manual_seed(0)
    actions = torch.randn(N, H, A, generator=g)

    # relevant context: the sample's own target chunk; the random one: another sample's
    def ctx(chunks):
        return Context(
            torch.ones(N, 1, 4, 8),
            torch.zeros(N, 1, 3),
            chunks[:, None],
            torch.ones(N, 1, H, dtype=bool),
            torch.ones(N, 1, dtype=bool),
            torch.zeros(N),
        )

    return actions, ctx(actions), ctx(actions.roll(1, dims=0))


def hinge_share(copy: bool) -> tuple[float, list[dict[str, float]]]:
    actions, rel, rand = toy()
    head = ToyHead(copy)
    spec = FitPolicySpec(steps=20, batch_size=16, lr=1e-3, log_every=5)

    def step(ids: np.ndarray, gen: torch.Generator):
        i = torch.as_tensor(ids)
        batch = Batch(
            torch.ones(len(i), 4, 8),
            torch.ones(len(i), 4, dtype=bool),
            torch.zeros(len(i), 3),
            actions[i],
            torch.ones(len(i), H, dtype=bool),
        )

        def sub(c):
            return Context(
                *(getattr(c, f)[i] for f in ("features", "states", "chunks", "chunk_mask", "valid", "distance"))
            )

        return head_loss(
            head,
            PairwiseGrounding(),
            batch,
            sub(rel),
            sub(rand),
            AdherenceSpec(weight=0.1, margin=0.01),
            generator=gen,
            prior=PriorSpec(kind="gaussian"),
        )

    summary = train(head.parameters(), spec, N, step, seed=0)
    return summary["hinge_share"], summary["curve"]


def test_a_head_ignoring_context_has_the_hinge_active_at_every_step():
    share, curve = hinge_share(copy=False)
    assert share == 1.0  # L_irrel == L_rel: the margin is never met
    assert [p["step"] for p in curve] == [5, 10, 15, 20] and all(p["hinge"] == 1.0 for p in curve)
    assert all(p["rel"] == p["irrel"] for p in curve)


def test_a_head_copying_context_never_has_it_active():
    share, curve = hinge_share(copy=True)
    assert share == 0.0  # L_rel ≈ 0, L_irrel large
    assert all(p["hinge"] == 0.0 and p["irrel"] > p["rel"] + 0.01 for p in curve)
