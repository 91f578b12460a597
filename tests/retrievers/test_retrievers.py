"""Retrievers: action-aware, visual, siglip2 (tiny random config, offline), the alignment loss and
the alignment accuracy. That a *trained* retriever beats an untrained one on real demonstrations
is tested with the stage, in tests/train/test_retriever_alignment.py."""

import numpy as np
import pytest
import torch

from ravla.backbones.base import TokenBatch
from ravla.errors import RavlaError
from ravla.retrievers.action_aware import ActionAwareRetriever
from ravla.retrievers.alignment import alignment_accuracy, info_nce
from ravla.retrievers.siglip2 import Siglip2Retriever, patchify
from ravla.retrievers.visual import VisualRetriever

torch.set_num_threads(1)


def tokens(b=3, n=10, e=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(b, n, dtype=torch.bool)
    mask[0, -3:] = False
    return TokenBatch(torch.randn(b, n, e, generator=g), mask, torch.tensor([False] * 6 + [True] * 4))


def test_action_aware_defaults_and_unit_keys():
    r = ActionAwareRetriever(ActionAwareRetriever.Options(), token_dim=16)
    assert (r.options.hidden, r.options.heads, r.options.layers, r.options.intermediate, r.options.tau) == (
        512,
        8,
        2,
        1024,
        0.01,
    )  # appendix E
    assert len(r.encoder.layers) == 2
    z = r.eval().embed(tokens())
    assert z.shape == (3, 512) and torch.allclose(z.norm(dim=-1), torch.ones(3), atol=1e-5)


def test_action_aware_ignores_padding_tokens():
    r = ActionAwareRetriever(ActionAwareRetriever.Options(hidden=32, heads=4, intermediate=64), token_dim=16).eval()
    t = tokens()
    z = r.embed(t)
    t2 = TokenBatch(t.tokens.clone(), t.mask, t.is_text)
    t2.tokens[0, -3:] = 50.0
    assert torch.allclose(r.embed(t2), z, atol=1e-5)


def test_visual_pools_image_tokens_only():
    t = tokens()
    z = VisualRetriever(token_dim=16).embed(t)
    expect = torch.nn.functional.normalize(t.tokens[:, :6].mean(1), dim=-1)
    assert torch.allclose(z, expect, atol=1e-6)
    assert not VisualRetriever.trainable


TINY = {
    "hidden_size": 32,
    "intermediate_size": 64,
    "num_hidden_layers": 2,
    "num_attention_heads": 2,
    "patch_size": 4,
    "num_patches": 64,
}


def test_patchify_matches_the_siglip2_processor_layout():
    x = torch.arange(2 * 3 * 8 * 12, dtype=torch.float32).reshape(2, 3, 8, 12)
    p = patchify(x, 4)
    assert p.shape == (2, 6, 48)
    # reference (Siglip2ImageProcessor.convert_image_to_patches on one channels-last image)
    img = x[1].permute(1, 2, 0).numpy()  # (H, W, C)
    ref = img.reshape(2, 4, 3, 4, 3).transpose(0, 2, 1, 3, 4).reshape(6, 48)
    assert np.array_equal(p[1].numpy(), ref)


def test_siglip2_tiny_random_config_offline():
    torch.manual_seed(0)
    r = Siglip2Retriever(Siglip2Retriever.Options(config=TINY, grid=4), cameras=["front", "wrist"])
    assert r.needs_images and r.dim == 32
    rng = np.random.default_rng(0)
    imgs = {c: torch.from_numpy(rng.integers(0, 255, (2, 24, 24, 3), dtype=np.uint8)) for c in ("front", "wrist")}
    z = r.embed(None, imgs)
    assert z.shape == (2, 32) and torch.allclose(z.norm(dim=-1), torch.ones(2), atol=1e-5)
    assert not torch.allclose(z[0], z[1])
    with pytest.raises(RavlaError, match="images"):
        r.embed(None, None)


def test_siglip2_without_weights_is_a_clear_error():
    with pytest.raises(RavlaError, match="retriever.model"):
        Siglip2Retriever(Siglip2Retriever.Options(model="/nonexistent/siglip2"), cameras=["front"])


def test_info_nce_prefers_aligned_pairs():
    g = torch.Generator().manual_seed(0)
    za = torch.nn.functional.normalize(torch.randn(8, 16, generator=g), dim=-1)
    near = torch.nn.functional.normalize(za + 0.05 * torch.randn(8, 16, generator=g), dim=-1)
    assert info_nce(za, near, 0.01) < info_nce(za, near.roll(1, 0), 0.01)
    assert info_nce(za, near, 0.01) < 0.1


def test_alignment_accuracy_with_tolerance():
    keys = torch.eye(5)
    pairs = np.array([[0, 0], [1, 1], [2, 3], [3, 0], [4, 4]])
    assert alignment_accuracy(keys, keys, pairs, tolerance=0) == pytest.approx(3 / 5)
    assert alignment_accuracy(keys, keys, pairs, tolerance=1) == pytest.approx(4 / 5)
