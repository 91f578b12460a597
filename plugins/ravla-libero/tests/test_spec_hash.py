"""keep_envs changes how many LIBERO envs stay built, not the episodes: it is read at its default
by the stage hashes (an existing store stays up to date when it is overridden); the image size is not."""

from pathlib import Path

from ravla.spec import load_spec

CONFIG = Path(__file__).resolve().parents[3] / "configs" / "libero-goal-heldout.yaml"
PRETRAIN = ("seed", "embodiment", "segments", "backbone", "head", "pretrain")


def test_keep_envs_is_not_in_the_stage_hashes():
    base = load_spec(CONFIG)
    kept = load_spec(CONFIG, ["embodiment.keep_envs=0"])
    smaller = load_spec(CONFIG, ["embodiment.image_size=64"])
    assert kept.embodiment.options.keep_envs == 0
    assert kept.section_hash(*PRETRAIN) == base.section_hash(*PRETRAIN)
    assert smaller.section_hash(*PRETRAIN) != base.section_hash(*PRETRAIN)
