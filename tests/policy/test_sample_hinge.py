"""``adherence.hinge``: the batch hinge max(0, m − (L_irrel − L_rel)) on the batch means, against the
per-sample hinge mean_i max(0, m − (l_irrel_i − l_rel_i)), on a toy problem whose per-sample errors
are set exactly: samples that clear the margin by a lot hide, in the batch means, samples that miss it."""

import pytest
import torch
from torch import nn

from ravla.errors import RavlaError
from ravla.grounding.pairwise import PairwiseGrounding
from ravla.policy.context import Context
from ravla.policy.losses import Batch, head_loss
from ravla.spec import AdherenceSpec, HeadSpec, load_spec

H, A, M = 4, 2, 0.01
# per sample: the relevant chunk's value c_i and the random chunk's d_i; the target is 0 and A^(0)
# is 0, so F = 0, l_rel_i = (s·c_i)², l_irrel_i = (s·d_i)² with the head's scale s = 1
C = torch.tensor([0.0, 0.0, 0.1, 0.2, 0.0])
D = torch.tensor([0.4, 0.3, 0.1, 0.1, 0.0])
# gaps l_irrel_i − l_rel_i: 0.16, 0.09, 0, −0.03 (and sample 4 has no valid step: left out)
# batch means over the valid steps: L_rel = 0.05 / 4, L_irrel = 0.27 / 4, gap 0.055 > m: hinge 0
# per sample: max(0, 0.01 − gap_i) = 0, 0, 0.01, 0.04 → mean 0.0125, active on 2 of the 4
PER_SAMPLE = 0.0125
# d/ds of max(0, m − s²(d_i² − c_i²)) at s = 1 where active: −2(d_i² − c_i²) = 0 and 0.06 → mean 0.015
PER_SAMPLE_GRAD = 0.015


class ScaleHead(nn.Module):
    """F̂ = s · the context's first chunk; A^(0) = 0."""

    def __init__(self):
        super().__init__()
        self.spec = HeadSpec(layers=2, hidden=8, heads=1)
        self.scale = nn.Parameter(torch.ones(()))

    def initial(self, batch, ctx, grounding, prior=None, *, train, generator=None):
        return torch.zeros(batch, H, A)

    def forward(self, x, k, state, features, mask, ctx, grounding):
        return self.scale * ctx.chunks[:, 0]


def _ctx(values: torch.Tensor) -> Context:
    n = len(values)
    chunks = values[:, None, None, None].expand(n, 1, H, A).clone()
    return Context(
        torch.ones(n, 1, 3, 4),
        torch.zeros(n, 1, 3),
        chunks,
        torch.ones(n, 1, H, dtype=torch.bool),
        torch.ones(n, 1, dtype=torch.bool),
        torch.zeros(n),
    )


def _loss(hinge: str, weight: float = 1.0, c: torch.Tensor = C, d: torch.Tensor = D):
    n = len(c)
    action_mask = torch.ones(n, H, dtype=torch.bool)
    action_mask[4] = False  # a sample without a valid step has no errors of its own
    batch = Batch(
        torch.ones(n, 3, 4), torch.ones(n, 3, dtype=torch.bool), torch.zeros(n, 3), torch.zeros(n, H, A), action_mask
    )
    head = ScaleHead()
    out = head_loss(
        head,
        PairwiseGrounding(),
        batch,
        _ctx(c),
        _ctx(d),
        AdherenceSpec(weight=weight, margin=M, hinge=hinge),
        generator=torch.Generator().manual_seed(0),
    )
    return head, out


def test_batch_hinge_is_zero_where_samples_violate_the_margin():
    _, out = _loss("batch")
    assert abs(out["irrel"].item() - out["rel"].item() - 0.055) < 1e-6  # the batch means clear m
    assert out["adhere"].item() == 0.0
    assert out["hinge"].item() == 0.0


def test_sample_hinge_averages_each_samples_own_violation():
    _, out = _loss("sample")
    assert abs(out["adhere"].item() - PER_SAMPLE) < 1e-7
    assert abs(out["hinge"].item() - 0.5) < 1e-7  # two of the four valid samples miss the margin
    # L_rel and L_irrel are still the batch means (what the report's columns show)
    assert abs(out["rel"].item() - 0.05 / 4) < 1e-7
    assert abs(out["irrel"].item() - 0.27 / 4) < 1e-7


def test_only_the_sample_hinge_has_a_gradient_here():
    grads = {}
    for hinge in ("batch", "sample"):
        head, out = _loss(hinge, weight=1.0)
        out["loss"].backward()
        grads[hinge] = head.scale.grad.item()
    # L_rel's own gradient: d/ds mean over valid steps of (s·c)² = 2·mean(c²) = 2·0.05 / 4
    assert abs(grads["batch"] - 2 * 0.05 / 4) < 1e-6
    assert abs(grads["sample"] - grads["batch"] - PER_SAMPLE_GRAD) < 1e-6


def test_both_hinges_are_zero_when_every_sample_clears_the_margin():
    d = torch.tensor([0.4, 0.3, 0.3, 0.3, 0.0])  # every valid sample's gap ≥ 0.05 > m
    for hinge in ("batch", "sample"):
        _, out = _loss(hinge, d=d)
        assert out["adhere"].item() == 0.0 and out["hinge"].item() == 0.0, hinge


def test_both_hinges_pay_the_margin_when_every_sample_ties():
    # every sample valid and tied (gap 0): each pays m, as the batch hinge does
    c = d = torch.full((5,), 0.1)
    _, per_sample = _loss("sample", c=c, d=d)
    _, batch = _loss("batch", c=c, d=d)
    assert abs(per_sample["adhere"].item() - M) < 1e-7 and abs(batch["adhere"].item() - M) < 1e-7
    assert per_sample["hinge"].item() == 1.0


def test_hinge_option_is_left_out_of_the_resolved_spec_at_its_default(tmp_path):
    assert AdherenceSpec().model_dump() == {"weight": 0.1, "margin": 0.01}  # old specs keep their hashes
    assert AdherenceSpec(hinge="sample").model_dump()["hinge"] == "sample"
    path = tmp_path / "s.yaml"
    path.write_text(
        "name: t\nembodiment: {kind: toy}\n"
        "methods: [{name: r, grounding: {kind: pairwise}, adherence: {hinge: per-step}}]\n"
    )
    with pytest.raises(RavlaError, match="hinge"):
        load_spec(path)


def test_the_hinge_is_part_of_what_a_method_is_fitted_from():
    from ravla.spec import MethodSpec

    batch = MethodSpec(name="a", grounding={"kind": "pairwise"}, adherence={})
    sample = MethodSpec(name="a", grounding={"kind": "pairwise"}, adherence={"hinge": "sample"})
    assert batch.fit_dump()["adherence"] == {"weight": 0.1, "margin": 0.01}  # as before the option
    assert sample.fit_dump()["adherence"]["hinge"] == "sample"  # changing it re-fits the method


@pytest.mark.slow  # a tiny compose to fit-policy (about 15 s)
def test_fit_policy_trains_a_per_sample_hinge_and_logs_its_share_of_samples():
    from ravla.testing import tiny_compose, tiny_spec

    methods = [
        {"name": "ra-vla-sample", "grounding": {"kind": "pairwise"}, "adherence": {"hinge": "sample", "margin": 10.0}}
    ]
    steps = {"steps": 3, "batch_size": 16, "lr": 1e-3, "threads": 1, "log_every": 1}
    run = tiny_compose(tiny_spec(methods=methods, fit_policy=steps), until="fit-policy")
    fit = run.summaries["fit-policy"]["ra-vla-sample"]
    assert fit["steps"] == 3
    # margin 10 exceeds every sample's gap: the hinge is active on every sample of every step
    assert [p["hinge"] for p in fit["curve"]] == [1.0, 1.0, 1.0] and fit["hinge_share"] == 1.0
    assert all(p["adhere"] > 0 for p in fit["curve"])
