"""The tiny backbone: input tokens + features, text padding, MiniLM text cache."""

import numpy as np
import pytest
import torch

from ravla.backbones.base import feature_mask
from ravla.backbones.text import MiniLMText
from ravla.backbones.tiny import TinyBackbone
from ravla.errors import RavlaError

torch.set_num_threads(1)


def backbone(**kw):
    torch.manual_seed(0)
    return TinyBackbone(
        TinyBackbone.Options(token_dim=32, dim=32, heads=2, grid=2, resize=32, text_tokens=12, **kw),
        cameras=["front", "wrist"],
    ).eval()


def images(b=2, seed=0):
    rng = np.random.default_rng(seed)
    return {c: torch.from_numpy(rng.integers(0, 255, (b, 40, 48, 3), dtype=np.uint8)) for c in ("front", "wrist")}


def test_tokens_and_features_shapes_and_padding():
    bb = backbone()
    tok, h, m = bb(images(), ["stack the box", "throw the trash into the red bin please"])
    n = 2 * 4 + 12
    assert tok.tokens.shape == (2, n, 32) and tok.mask.shape == (2, n)
    assert tok.is_text.sum() == 12 and not tok.is_text[:8].any()
    assert h.shape == (2, n, 32) and torch.equal(m, tok.mask)
    assert tok.mask[0].sum() < tok.mask[1].sum()  # the shorter instruction has more padding
    assert torch.equal(feature_mask(h), m)  # padding rows are exactly zero, real rows are not
    assert bb.n_tokens == n


def test_features_depend_on_images_and_text():
    bb = backbone()
    with torch.no_grad():
        _, h1, _ = bb(images(seed=0), ["close the drawer"] * 2)
        _, h2, _ = bb(images(seed=1), ["close the drawer"] * 2)
        _, h3, _ = bb(images(seed=0), ["press the pedal"] * 2)
    assert not torch.allclose(h1, h2) and not torch.allclose(h1, h3)


def test_text_embeddings_are_real_minilm_and_cached():
    enc = MiniLMText.shared()
    a = enc.embed("close the drawer", 16)
    assert a.shape[1] == 384 and a.shape[0] == len(enc.tokenizer("close the drawer")["input_ids"])
    assert enc.embed("close the drawer", 16) is a  # cached per instruction
    b = enc.embed("close the drawer", 3)
    assert b.shape[0] == 3


def test_missing_camera_is_a_ravla_error():
    with pytest.raises(RavlaError, match="wrist"):
        backbone().tokens({"front": images()["front"]}, ["x", "y"])


def test_gradients_reach_the_stem():
    bb = backbone().train()
    _, h, m = bb(images(), ["a", "b"])
    h.sum().backward()
    assert bb.stem[0].weight.grad.abs().sum() > 0


def test_coords_add_two_position_channels_and_are_left_out_of_the_dump_at_their_default():
    plain, coord = backbone(), backbone(coords=True)
    assert plain.stem[0].in_channels == 3 and coord.stem[0].in_channels == 5
    assert "coords" not in TinyBackbone.Options().model_dump()
    assert TinyBackbone.Options(coords=True).model_dump()["coords"] is True
    seen = []
    coord.stem[0].register_forward_pre_hook(lambda mod, args: seen.append(args[0].detach().clone()))
    with torch.no_grad():
        before = coord.tokens(images(), ["x", "y"]).tokens
    x = seen[0]  # (B, 5, 32, 32): RGB in [-1, 1], then column and row
    assert x.shape[1] == 5
    assert torch.allclose(x[0, 3, 0], torch.linspace(-1, 1, 32)) and torch.allclose(
        x[0, 4, :, 0], torch.linspace(-1, 1, 32)
    )
    assert torch.equal(x[0, 3:], x[1, 3:])  # the same for every image
    with torch.no_grad():
        coord.stem[0].weight[:, 3:] += 0.5  # the coordinate channels' weights are used
        after = coord.tokens(images(), ["x", "y"]).tokens
    assert not torch.allclose(before[:, :8], after[:, :8])


def test_a_spec_with_coords_hashes_its_backbone_differently():
    from pathlib import Path

    from ravla.spec import load_spec

    path = Path(__file__).parents[2] / "configs" / "quickstart.yaml"
    a, b = load_spec(path), load_spec(path, ["backbone.coords=true"])
    assert "coords" not in a.resolved()["backbone"] and b.resolved()["backbone"]["coords"] is True
    assert a.section_hash("backbone") != b.section_hash("backbone")
