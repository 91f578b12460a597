"""``ravla bench train`` times the same head on a backbone trained with it (tiny) and on a frozen one
read from its cache: the frozen one trains none of its parameters."""

import pytest
import torch

from ravla.bench.train import measure, parse_backbone
from ravla.spec import HeadSpec

torch.set_num_threads(1)


def test_backbone_options_are_read_from_the_command_line_form():
    assert parse_backbone("tiny") == ("tiny", {})
    assert parse_backbone("efficientnet-lite0/grid=4/resize=64") == ("efficientnet-lite0", {"grid": 4, "resize": 64})


@pytest.mark.slow  # builds MiniLM and the pretrained encoder
def test_both_backbones_are_timed_and_only_tiny_trains_its_own_parameters():
    res = measure(
        ["tiny/grid=2/resize=16/token_dim=32/dim=32/heads=2", "efficientnet-lite0/resize=32/text_tokens=8"],
        samples=8,
        batch=4,
        steps=1,
        warmup=0,
        head_spec=HeadSpec(layers=2, hidden=32, heads=2, horizon=16),
        image_size=32,
        state_dim=3,
        action_dim=2,
    )
    tiny, frozen = res["rows"]
    assert not tiny["frozen"] and tiny["params"]["trained_backbone"] > 0
    assert frozen["frozen"] and frozen["params"]["trained_backbone"] == 0 and frozen["params"]["backbone"] > 4e6
    assert frozen["features"] == [2 * 4 + 8, 112 + 8 + 2]  # 2 x 2 patches per camera at resize 32
    for r in res["rows"]:
        for key in ("pretrain_steps_per_s", "fit_policy_ra_vla_steps_per_s", "fit_policy_raea_steps_per_s"):
            assert r[key] > 0
