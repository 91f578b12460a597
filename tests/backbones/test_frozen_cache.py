"""pretrain's cache of a frozen backbone's outputs: computed once and kept across pretrain runs
(reused after other training or fusion options, rebuilt when what the tokens are made from changes
or its bytes do not match), and augmentation as a fixed number of cached, shifted views."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch

from ravla.backbones.efficientnet import EfficientNetBackbone
from ravla.errors import RavlaError
from ravla.stages.frozen_cache import KEYED, FrozenCache
from ravla.store import open_store
from ravla.testing import tiny_spec

torch.set_num_threads(1)

SMALL = {"kind": "efficientnet-lite0", "resize": 32, "text_tokens": 8}
VANILLA = [{"name": "vanilla", "grounding": {"kind": "none"}}]


@pytest.fixture
def encoder_calls(monkeypatch):
    """How many batches the frozen encoder (``tokens``) has been run on."""
    calls = {"n": 0}
    tokens = EfficientNetBackbone.tokens

    def counted(self, images, instructions):
        calls["n"] += 1
        return tokens(self, images, instructions)

    monkeypatch.setattr(EfficientNetBackbone, "tokens", counted)
    return calls


def _spec(tmp_path, backbone=None, **pretrain):
    return tiny_spec(
        backbone={**SMALL, **(backbone or {})},
        methods=VANILLA,
        store={"kind": "zarr", "root": str(tmp_path)},
        pretrain={"steps": 2, "batch_size": 16, "lr": 1e-3, "threads": 1, **pretrain},
    )


def _pretrain(spec):
    from ravla.runner import compose
    from ravla.testing.compose import EMBODIMENT, as_kind
    from ravla.testing.toy import ToyEmbodiment

    with as_kind("embodiments", ToyEmbodiment, EMBODIMENT):
        results = compose(spec, until="pretrain", embodiment=ToyEmbodiment())
    by = {r.name: r for r in results}
    assert by["pretrain"].status == "ran"
    store = open_store(spec)
    return by["pretrain"].summary, np.load(store.stage_dir("pretrain") / "cache" / "tokens.npy"), store


@pytest.mark.slow
def test_a_pretrain_run_again_with_other_training_or_fusion_options_reuses_the_encoders_outputs(
    tmp_path, encoder_calls
):
    first, tokens, _ = _pretrain(_spec(tmp_path))
    assert first["cache"]["reused"] is False and encoder_calls["n"] > 0

    encoder_calls["n"] = 0
    second, again, store = _pretrain(_spec(tmp_path, steps=3, schedule="cosine"))
    assert second["steps"] == 3 and second["cache"]["reused"] is True
    assert encoder_calls["n"] == 0  # the images never went through the encoder again
    assert np.array_equal(again, tokens)

    # a fusion stage reads the same tokens: reused too, and its features are the trained stage's
    third, _, store = _pretrain(_spec(tmp_path, backbone={"fusion_layers": 1, "fusion_width": 16, "fusion_heads": 2}))
    assert third["cache"]["reused"] is True and encoder_calls["n"] == 0
    assert np.load(store.stage_dir("pretrain") / "cache" / "features.npy").shape[-1] == 16

    from ravla.store.artifacts import stage_problems

    assert stage_problems(store) == []
    assert len([p for p in (store.stage_root() / KEYED).iterdir()]) == 1  # only the newest key is kept


@pytest.mark.slow
def test_a_changed_token_option_or_damaged_bytes_rebuild_the_cache(tmp_path, encoder_calls, caplog):
    first, tokens, store = _pretrain(_spec(tmp_path))
    encoder_calls["n"] = 0
    grid, _, _ = _pretrain(_spec(tmp_path, backbone={"grid": 1}, steps=3))
    assert grid["cache"]["reused"] is False and encoder_calls["n"] > 0
    assert grid["cache"]["tokens"][0] < first["cache"]["tokens"][0]  # one patch per camera

    _pretrain(_spec(tmp_path))  # back to the first options: the encoder runs (only the newest key is kept)
    keyed = next((store.stage_root() / KEYED).iterdir())
    key_tokens = keyed / "tokens.npy"
    damaged = np.load(key_tokens)
    damaged[0, 0, 0] += 1.0
    np.save(key_tokens, damaged)  # written through: the stage's hard link sees it too
    encoder_calls["n"] = 0
    with caplog.at_level(logging.WARNING, logger="ravla.stages.frozen_cache"):
        again, rebuilt, store = _pretrain(_spec(tmp_path, steps=3))
    assert again["cache"]["reused"] is False and encoder_calls["n"] > 0
    assert "tokens.npy" in caplog.text and "does not match its recorded hash" in caplog.text
    assert np.array_equal(rebuilt, tokens)  # computed again, not the damaged bytes


@pytest.mark.slow
def test_cached_views_are_shifted_copies_drawn_in_training_and_encode_reads_view_0(tmp_path):
    from ravla.runner import compose
    from ravla.testing.compose import EMBODIMENT, as_kind
    from ravla.testing.toy import ToyEmbodiment

    spec = _spec(tmp_path, views=3, shift=4)
    with as_kind("embodiments", ToyEmbodiment, EMBODIMENT):
        results = {r.name: r for r in compose(spec, until="encode", embodiment=ToyEmbodiment())}
    cache = results["pretrain"].summary["cache"]
    n = cache["samples"]
    assert cache["views"] == 3
    store = open_store(spec)
    d = store.stage_dir("pretrain") / "cache"
    tokens, features = np.load(d / "tokens.npy"), np.load(d / "features.npy")
    assert tokens.shape[0] == features.shape[0] == 3 * n and np.load(d / "frame.npy").shape[0] == n
    img = ~np.load(d / "is_text.npy")
    for v in (1, 2):  # each further view's image tokens differ from view 0's; the text tokens do not
        assert not np.allclose(tokens[v * n : (v + 1) * n][:, img], tokens[:n][:, img])
        assert np.array_equal(tokens[v * n : (v + 1) * n][:, ~img], tokens[:n][:, ~img])
    assert results["encode"].summary["train"]["from"] == "pretrain/cache"
    assert np.array_equal(np.load(store.stage_dir("encode") / "train" / "features.npy"), features[:n])
    from ravla.stages.pretrain import summary_line

    assert "frozen backbone's 3 views cached" in summary_line(results["pretrain"].summary)
    resolved = spec.resolved()["pretrain"]
    assert resolved["views"] == 3 and "views" not in _spec(tmp_path).resolved()["pretrain"]


def test_a_training_batch_draws_a_view_per_sample():
    cache = FrozenCache(np.zeros((12, 1, 1)), np.ones((12, 1), bool), np.zeros(1, bool), None, n=4, views=3)
    gen = torch.Generator().manual_seed(0)
    ids = np.array([0, 1, 2, 3] * 25)
    rows = cache.rows(ids, gen)
    assert np.array_equal(rows % 4, ids) and set(rows // 4) == {0, 1, 2}
    one = FrozenCache(np.zeros((4, 1, 1)), np.ones((4, 1), bool), np.zeros(1, bool), None, n=4, views=1)
    assert np.array_equal(one.rows(ids, gen), ids)


@pytest.mark.parametrize(
    ("backbone", "pretrain", "where", "says"),
    [
        ({"kind": "tiny"}, {"views": 2, "shift": 4}, "pretrain.views", "set pretrain.views to 1"),
        (SMALL, {"views": 2}, "pretrain.views", "set pretrain.shift"),
        (SMALL, {"shift": 4}, "pretrain.shift", "set pretrain.views (e.g. 4) or pretrain.shift to 0"),
    ],
)
def test_views_that_cannot_mean_anything_are_one_line_naming_the_field(backbone, pretrain, where, says):
    from ravla.registry import registry
    from ravla.stages.pretrain import check_views

    spec = tiny_spec(backbone=backbone, methods=VANILLA, pretrain={"steps": 1, **pretrain})
    built = registry().build("backbones", spec.backbone, cameras=["top", "wrist"], image_size=(32, 32))
    with pytest.raises(RavlaError) as err:
        check_views(spec, built)
    assert err.value.where == where and says in str(err.value) and "\n" not in str(err.value)


def test_the_key_file_is_written_last(tmp_path):
    from ravla.stages.frozen_cache import save_keyed

    arrays = {"tokens": np.ones((2, 3, 4), np.float32), "token_mask": np.ones((2, 3), bool)}
    arrays["is_text"] = np.zeros(3, bool)
    (tmp_path / "0123456789abcdef-old").mkdir()
    save_keyed(tmp_path, "f" * 64, arrays)
    (only,) = list(tmp_path.iterdir())
    record = json.loads((only / "key.json").read_text())
    assert only.name == "f" * 16 and record["key"] == "f" * 64 and set(record["sha256"]) == set(arrays)
