"""The action head is a plugin group (issue 17 item 4): ``ravla.heads``, base class
``ravla.policy.head_base.ActionHead``, the built-in ``dit``; a method names its head with
``methods[i].head`` and a head from outside ravla trains and samples through the same stages.

``MeanStateHead`` below is such a head, written as a third party would: a regression head (no flow)
that maps the pooled features and the state to a chunk, trained by masked MSE to the grounding's
target and blended by the grounding's output — another kind of head, not a copy of the DiT."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pydantic import Field
from torch import nn

from ravla.errors import RavlaError
from ravla.policy.head import DiTHead
from ravla.policy.head_base import ActionHead, build_head
from ravla.registry import GROUPS, SINGULAR, Options, registry
from ravla.spec import HeadSpec, spec_from_dict
from ravla.testing import ToyEmbodiment, as_kind, check_head, tiny_compose, tiny_spec
from ravla.testing.compose import EMBODIMENT

torch.set_num_threads(1)


class MeanStateHead(ActionHead):
    """Regresses the chunk from the mean of H_t and the state."""

    class Options(Options):
        horizon: int = Field(16, ge=1)
        hidden: int = Field(16, ge=1)

    def __init__(self, options, *, feature_dim, state_dim, action_dim, **context):
        super().__init__()
        self.options, self.horizon = options, options.horizon
        self.feature_dim, self.state_dim, self.action_dim = feature_dim, state_dim, action_dim
        self.net = nn.Sequential(
            nn.Linear(feature_dim + state_dim, options.hidden),
            nn.SiLU(),
            nn.Linear(options.hidden, options.horizon * action_dim),
        )

    def _chunk(self, features, mask, state):
        w = (features.abs().sum(-1) > 0).float() if mask is None else mask.float()
        pooled = (features * w[..., None]).sum(1) / w.sum(1, keepdim=True).clamp_min(1.0)
        return self.net(torch.cat([pooled, state], -1)).view(-1, self.horizon, self.action_dim)

    def loss(self, grounding, batch, ctx, rand_ctx=None, adherence=None, *, generator=None, prior=None, shard=None):
        target = grounding.target(batch.actions, ctx)
        m = batch.action_mask.float()[..., None]
        mse = (((self._chunk(batch.features, batch.mask, batch.state) - target) ** 2) * m).sum() / (
            m.sum() * self.action_dim
        ).clamp_min(1.0)
        return {"loss": mse, "rel": mse.detach()}

    def sample(
        self, features, mask, state, ctx, grounding, prior=None, *, steps=None, velocity_scale=1.0, generator=None
    ):
        return grounding.output(self._chunk(features, mask, state), ctx)


class NoSample(ActionHead):  # forgets an abstract method
    class Options(Options):
        pass

    def loss(self, *a, **k):
        return {}


def test_heads_is_a_group_with_its_base_class_and_the_dit_built_in():
    assert GROUPS["heads"] == "ravla.heads" and SINGULAR["heads"] == "head"
    assert registry().get("heads", "dit") is DiTHead and issubclass(DiTHead, ActionHead)
    assert DiTHead.Options is HeadSpec  # the top-level head section is the dit's options


def test_a_head_without_sample_is_refused_by_name():
    reg = registry()
    info = reg.add("heads", "no-sample", NoSample, distribution="ravla-contrib-demo")
    try:
        assert info.mismatch and "lacks method sample of ravla.policy.head_base.ActionHead" in info.error
    finally:
        reg.remove("heads", "no-sample")


def test_build_head_makes_the_dit_from_a_checkpoints_options_and_others_through_the_registry():
    dit = build_head("dit", {"layers": 2, "hidden": 16, "heads": 2}, feature_dim=8, state_dim=3, action_dim=2)
    assert isinstance(dit, DiTHead) and dit.spec.hidden == 16 and dit.default_steps == 4
    with as_kind("heads", MeanStateHead, "mean-state"):
        other = build_head("mean-state", {"hidden": 4}, feature_dim=8, state_dim=3, action_dim=2)
        assert isinstance(other, MeanStateHead) and other.options.hidden == 4
        with pytest.raises(RavlaError, match="extra field not permitted"):
            build_head("mean-state", {"layers": 2}, feature_dim=8, state_dim=3, action_dim=2, where="m.head")


def _spec(**method):
    return tiny_spec(methods=[{"name": "m", "grounding": {"kind": "pairwise"}, **method}])


def test_a_method_without_a_head_resolves_and_hashes_as_before_heads_were_a_group():
    spec = _spec()
    assert spec.methods[0].head is None and "head" not in spec.resolved()["methods"][0]
    assert "head" not in spec.methods[0].fit_dump()


def test_the_top_level_head_spelled_out_is_the_same_method():
    plain = _spec()
    spelled = _spec(head={"kind": "dit", "layers": 2, "hidden": 32, "heads": 2})  # tiny_spec's head
    assert spelled.methods[0].head is None
    assert spelled.section_hash("methods", "head") == plain.section_hash("methods", "head")
    other = _spec(head={"kind": "dit", "layers": 2, "hidden": 16, "heads": 2})
    assert other.methods[0].head.kind == "dit" and other.methods[0].head.options.hidden == 16
    assert other.resolved()["methods"][0]["head"]["hidden"] == 16
    assert other.section_hash("methods") != plain.section_hash("methods")
    with as_kind("embodiments", ToyEmbodiment, EMBODIMENT):  # the tiny spec's embodiment
        assert spec_from_dict(other.resolved()).resolved() == other.resolved()  # round trip


def test_a_method_head_is_typed_and_its_horizon_checked():
    with pytest.raises(RavlaError, match=r"methods\[0\]\.head\.hidden_size: extra field not permitted"):
        _spec(head={"kind": "dit", "hidden_size": 3})
    with pytest.raises(RavlaError, match="unknown head 'unet'; installed: dit"):
        _spec(head={"kind": "unet"})
    with pytest.raises(RavlaError, match=r"methods.m.head.horizon \(8\) must equal segments.horizon \(16\)"):
        _spec(head={"kind": "dit", "horizon": 8})


def test_a_third_party_head_passes_the_kit_and_trains_in_a_tiny_compose():
    check_head(MeanStateHead, {"hidden": 8})  # includes a tiny compose with methods[i].head: mean-state


@pytest.mark.slow
def test_a_third_party_head_beside_ricl_and_the_vanilla_vla():
    with as_kind("heads", MeanStateHead, "mean-state"):
        run = tiny_compose(
            tiny_spec(
                methods=[
                    {"name": "vanilla", "grounding": {"kind": "none"}},
                    {"name": "regress", "grounding": {"kind": "ricl"}, "head": {"kind": "mean-state"}},
                    {"name": "regress-vanilla", "grounding": {"kind": "none"}, "head": {"kind": "mean-state"}},
                ]
            )
        )
        fp = run.summaries["fit-policy"]
        assert fp["vanilla"].get("reused") == "pretrain" and "head" not in fp["vanilla"]
        # a head of its own is trained even for the context-free method (there is no pretrained one)
        assert fp["regress-vanilla"]["head"] == "mean-state" and fp["regress-vanilla"]["steps"] > 0
        assert np.isfinite(fp["regress"]["loss_last"]) and "regress" in run.summaries["evaluate"]


def test_ravla_plugins_lists_the_dit_with_its_options():
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "plugins"],
        capture_output=True,
        text=True,
        timeout=300,
        env={**__import__("os").environ, "COLUMNS": "200"},
    )
    assert r.returncode == 0, r.stderr
    row = next(line for line in r.stdout.splitlines() if "heads" in line and "dit" in line)
    assert "layers=16" in row and "hidden=256" in row and "ravla" in row
