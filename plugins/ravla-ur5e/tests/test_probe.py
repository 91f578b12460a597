"""ravla_ur5e.probe: the attention probe of focus-body positions from a backbone's image tokens."""

import json

import numpy as np
import pytest

from ravla_ur5e.probe import attention_rmse, centres, first_frames, main, parse_backbone


def _marked(s: int, side: int, marker: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise tokens (s, side², 8) with one patch per instance marked in channel 0 by ``marker``;
    targets: an affine map (in mm) of the marked patch's centre."""
    rng = np.random.default_rng(seed)
    c = centres(side * side)
    tokens = rng.normal(0.0, 1.0, (s, side * side, 8))
    at = rng.integers(0, side * side, s)
    tokens[np.arange(s), at, 0] += marker
    y = c[at] @ np.array([[120.0, 10.0], [-15.0, 90.0]]) + np.array([400.0, -50.0])
    return tokens, c, y


def test_the_probe_reads_a_marked_patchs_place_and_cannot_make_it_up_from_noise():
    tokens, c, y = _marked(60, 6, marker=6.0)
    spread = y.std(0)
    assert (attention_rmse(tokens, c, y) < 0.35 * spread).all()
    blind, _, _ = _marked(60, 6, marker=0.0)  # the same targets' kind, nothing in the tokens says where
    assert (attention_rmse(blind, c, y) > 0.8 * spread).all()


def test_a_backbone_is_a_kind_and_yaml_options():
    assert parse_backbone("efficientnet-lite0 blocks=5 grid=null") == {
        "kind": "efficientnet-lite0",
        "blocks": 5,
        "grid": None,
    }
    with pytest.raises(Exception, match="option=value"):
        parse_backbone("efficientnet-lite0 blocks")


@pytest.mark.slow
def test_the_command_probes_every_focus_body_with_every_backbone_and_refuses_bad_options(capsys):
    main(["--tasks", "press-pedal", "--seeds", "10", "--image-size", "64", "--backbone", "efficientnet-lite0 grid=4"])
    record = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = {(r["body"], r["backbone"]): r for r in record["rows"]}
    assert set(rows) == {("can", "pixels 12x12"), ("can", "efficientnet-lite0 grid=4")}
    assert rows["can", "efficientnet-lite0 grid=4"]["tokens"] == 16 and rows["can", "pixels 12x12"]["tokens"] == 144
    _, where, _ = first_frames("press-pedal", range(0, 10), 64)
    spread = float(np.sqrt((where[:, 0].std(0) ** 2).mean())) * 1000  # the can's x, y over the instances
    assert rows["can", "pixels 12x12"]["spread_mm"] == pytest.approx(spread, abs=0.06)
    for argv, message in (
        (["--backbone", "efficientnet-lite0 no_such_option=1"], "--backbone efficientnet-lite0"),
        (["--seeds", "4"], "at least 10 instances"),
    ):
        with pytest.raises(SystemExit) as exc:
            main(["--tasks", "press-pedal", *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err
