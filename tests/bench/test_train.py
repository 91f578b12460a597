"""``ravla bench train`` times the same head on a backbone trained with it (tiny) and on a frozen one
read from its cache: the frozen one trains none of its parameters."""

import pytest
import torch

from ravla.bench.train import measure, parse_backbone
from ravla.spec import HeadSpec

torch.set_num_threads(1)


def small_measure(backbones: list[str]) -> dict:
    """``measure`` at a size that runs in seconds: 8 samples, batch 4, one step, a 2-block head."""
    return measure(
        backbones,
        samples=8,
        batch=4,
        steps=1,
        warmup=0,
        head_spec=HeadSpec(layers=2, hidden=32, heads=2, horizon=16),
        image_size=32,
        state_dim=3,
        action_dim=2,
    )


def test_backbone_options_are_read_from_the_command_line_form():
    assert parse_backbone("tiny") == ("tiny", {})
    assert parse_backbone("efficientnet-lite0/grid=4/resize=64") == ("efficientnet-lite0", {"grid": 4, "resize": 64})


@pytest.mark.slow  # builds MiniLM and the pretrained encoder
def test_both_backbones_are_timed_and_only_tiny_trains_its_own_parameters():
    res = small_measure(
        ["tiny/grid=2/resize=16/token_dim=32/dim=32/heads=2", "efficientnet-lite0/resize=32/text_tokens=8"]
    )
    tiny, frozen = res["rows"]
    assert not tiny["frozen"] and tiny["params"]["trained_backbone"] > 0
    assert frozen["frozen"] and frozen["params"]["trained_backbone"] == 0 and frozen["params"]["backbone"] > 4e6
    assert frozen["features"] == [2 * 4 + 8, 112 + 8 + 2]  # 2 x 2 patches per camera at resize 32
    for r in res["rows"]:
        for key in ("pretrain_steps_per_s", "fit_policy_ra_vla_steps_per_s", "fit_policy_raea_steps_per_s"):
            assert r[key] > 0


@pytest.mark.slow
def test_a_fusion_stage_is_trained_in_pretrain_and_only_it(training_record):
    """With efficientnet-lite0's fusion stage the pretrain step trains it with the head: its
    parameters reach one optimiser (pretrain's), the encoder's none; features are the stage's width."""
    built, optimised = training_record.built, training_record.optimised
    res = small_measure(["efficientnet-lite0/resize=32/text_tokens=8/fusion_layers=1/fusion_width=32"])
    (row,) = res["rows"]
    assert row["frozen"] and row["features"] == [2 * 4 + 8, 32]
    (bb,) = built
    fusion, encoder = {id(p) for p in bb.fusion.parameters()}, {id(p) for p in bb.net.parameters()}
    assert row["params"]["trained_backbone"] == sum(p.numel() for p in bb.fusion.parameters()) > 0
    assert len(optimised) == 3 and sum(fusion <= ids for ids in optimised) == 1  # pretrain's only
    assert not any(encoder & ids for ids in optimised)
    assert row["pretrain_steps_per_s"] > 0
