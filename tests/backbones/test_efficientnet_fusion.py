"""``efficientnet-lite0``'s optional fusion stage (``fusion_layers`` > 0, a deviation off by
default): transformer layers over the frozen encoder's tokens, trained with the head in pretrain on
the cached tokens (the encoder still never trained), frozen afterwards, saved in the backbone
checkpoint, and the cache's features made again with the trained stage so encode's train split is
what the trained backbone computes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ravla.backbones.base import TokenBatch
from ravla.backbones.efficientnet import EfficientNetBackbone, weights_path
from ravla.errors import RavlaError
from ravla.testing import check_backbone, tiny_compose, tiny_spec

torch.set_num_threads(1)

FUSED = {"kind": "efficientnet-lite0", "resize": 32, "text_tokens": 8, "fusion_layers": 1, "fusion_width": 32}
METHODS = [
    {"name": "vanilla", "grounding": {"kind": "none"}},
    {"name": "raea", "grounding": {"kind": "concat", "k": 1}},
    {"name": "ra-vla", "grounding": {"kind": "pairwise"}, "adherence": {}},
]


def build(**options):
    opts = {k: v for k, v in FUSED.items() if k != "kind"}
    return EfficientNetBackbone(EfficientNetBackbone.Options(**{**opts, **options}), cameras=["top", "wrist"])


def test_only_the_fusion_stage_is_trainable_and_saved_and_it_loads_strictly():
    bb = build()
    trainable = {n for n, p in bb.named_parameters() if p.requires_grad}
    assert trainable and all(n.startswith("fusion.") for n in trainable)
    assert not any(p.requires_grad for p in bb.net.parameters())
    assert bb.feature_dim == 32 and bb.token_dim == 112 + 8 + 2 and bb.trains_features
    state = bb.state_dict()
    assert state and all(k.startswith("fusion.") for k in state)
    other = build()
    other.load_state_dict(state)
    assert all(torch.equal(v, other.state_dict()[k]) for k, v in state.items())
    with pytest.raises(RavlaError, match="missing"):
        other.load_state_dict({})
    with pytest.raises(RavlaError, match="unexpected"):
        other.load_state_dict({**state, "net._bn0.weight": torch.zeros(32)})
    assert not build(fusion_layers=0).trains_features  # the default: nothing trained
    with pytest.raises(RavlaError, match="divisible"):
        build(fusion_width=30)


@pytest.mark.slow  # loads MiniLM
def test_the_fusion_stage_reads_image_and_text_tokens_and_keeps_padding_zero():
    bb = build().eval()
    rng = np.random.default_rng(0)
    imgs = {c: torch.from_numpy(rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)) for c in ("top", "wrist")}
    with torch.no_grad():
        tok = bb.tokens(imgs, ["close the drawer", "x"])
        h, m = bb.features(tok)
        other, _ = bb.features(TokenBatch(tok.tokens.clone(), tok.mask, tok.is_text))
    assert h.shape == (2, tok.tokens.shape[1], 32) and torch.equal(m, tok.mask)
    assert h[1, ~m[1]].eq(0).all() and not h[1, m[1]].eq(0).all(dim=-1).any()
    assert torch.equal(h, other)
    # the first image token's feature depends on the text (attention mixes them), unlike the identity
    changed = tok.tokens.clone()
    changed[:, tok.is_text] = tok.tokens[:, tok.is_text] * 2
    with torch.no_grad():
        h2, _ = bb.features(TokenBatch(changed, tok.mask, tok.is_text))
    assert not torch.allclose(h2[:, 0], h[:, 0])


@pytest.mark.slow
def test_the_backbone_with_a_fusion_stage_passes_the_conformance_kit():
    check_backbone(EfficientNetBackbone, {k: v for k, v in FUSED.items() if k != "kind"})


@pytest.mark.slow
def test_pretrain_trains_the_fusion_stage_not_the_encoder_and_encode_reads_the_trained_features(training_record):
    built, initial, optimised = training_record.built, training_record.initial, training_record.optimised
    run = tiny_compose(tiny_spec(backbone=FUSED, methods=METHODS), until="fit-policy")
    pre = run.summaries["pretrain"]
    assert pre["steps"] == 2 and pre["cache"]["samples"] == pre["segments"]
    trained = built[0]  # pretrain's
    fusion = {id(p) for p in trained.fusion.parameters()}
    encoder = {id(p) for bb in built for p in bb.net.parameters()}
    assert fusion <= optimised[0] and not encoder & set().union(*optimised)  # pretrain's optimiser: fusion + head
    assert not any(fusion & ids for ids in optimised[1:])  # fit-policy's: never the backbone
    from ravla.stages.encode import load_backbone
    from ravla.store.cache import load_split

    after, _ = load_backbone(run.store)
    assert all(torch.equal(v, trained.state_dict()[k]) for k, v in after.state_dict().items())
    assert any(not torch.equal(v, initial[0][k]) for k, v in after.state_dict().items())  # pretrain trained it
    cache = load_split(run.store.stage_dir("pretrain") / "cache")
    with torch.no_grad():
        h, _ = after.eval().features(
            TokenBatch(
                torch.from_numpy(np.array(cache["tokens"])),
                torch.from_numpy(np.array(cache["token_mask"])),
                torch.from_numpy(np.array(cache["is_text"])),
            )
        )
    encoded = np.load(run.store.stage_dir("encode") / "train" / "features.npy")
    assert run.summaries["encode"]["train"]["from"] == "pretrain/cache"
    np.testing.assert_allclose(encoded, h.numpy(), atol=1e-5)
    state = torch.load(weights_path(), weights_only=True)
    assert all(torch.equal(v, state[k]) for k, v in after.net.state_dict().items())  # the encoder untouched


def test_the_fusion_options_stay_out_of_the_resolved_spec_at_their_defaults():
    """Specs written before the option existed keep their stage hashes (the stores made from them
    are not re-run); set, every fusion option is in the spec and in the backbone's hash."""
    plain = tiny_spec(backbone={"kind": "efficientnet-lite0"})
    assert not any(k.startswith("fusion_") for k in plain.resolved()["backbone"])
    fused = tiny_spec(backbone={"kind": "efficientnet-lite0", "fusion_layers": 2})
    assert fused.resolved()["backbone"]["fusion_layers"] == 2
    assert fused.section_hash("backbone") != plain.section_hash("backbone")
    wider = tiny_spec(backbone={"kind": "efficientnet-lite0", "fusion_layers": 2, "fusion_width": 64})
    assert wider.section_hash("backbone") != fused.section_hash("backbone")
