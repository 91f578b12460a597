"""pretrain.stride and pretrain.shift: what the backbone is trained on, and that a spec without
them keeps its hashes."""

import torch
import toy_world as tw

import ravla.stages.pretrain as pretrain
from ravla.spec import PretrainSpec
from ravla.stages.context import StageContext
from ravla.train.augment import random_shift

torch.set_num_threads(1)
TRAIN, HELD = ["reach-left", "reach-right"], ["visit-two"]


def test_random_shift_moves_each_image_within_the_pad():
    g = torch.Generator().manual_seed(0)
    img = torch.zeros(64, 12, 12, 3, dtype=torch.uint8)
    img[:, 5:7, 5:7] = 255  # one bright 2x2 square in the middle of every image
    out = random_shift(img, 3, g)
    assert out.shape == img.shape and out.dtype == torch.uint8
    rows = [torch.nonzero(o[..., 0] == 255) for o in out]
    offsets = {(int(r[:, 0].min()) - 5, int(r[:, 1].min()) - 5) for r in rows}
    assert all(len(r) == 4 for r in rows)  # the square is moved, never cut or blurred
    assert all(abs(dy) <= 3 and abs(dx) <= 3 for dy, dx in offsets)
    assert len(offsets) > 10  # per-image offsets, not one for the batch


def test_random_shift_with_no_pad_is_the_identity():
    img = torch.randint(0, 255, (4, 8, 8, 3), dtype=torch.uint8)
    assert random_shift(img, 0, torch.Generator()) is img


def test_pretrain_options_are_left_out_of_the_dump_at_their_defaults():
    assert set(PretrainSpec().model_dump()) == {
        "steps",
        "batch_size",
        "lr",
        "weight_decay",
        "threads",
        "grad_clip",
        "checkpoint_every",
    }
    assert PretrainSpec(stride=1, shift=4).model_dump()["stride"] == 1
    assert PretrainSpec(schedule="cosine").model_dump()["schedule"] == "cosine"
    assert PretrainSpec(ema=0.999).model_dump()["ema"] == 0.999


def test_the_lr_schedule_and_ema_are_hashed_only_when_set():
    spec = tw.make_spec(TRAIN, HELD, steps=(2, 2, 2))
    for section in ("pretrain", "fit_retriever", "fit_policy"):
        for field, default, other in (("schedule", "constant", "cosine"), ("ema", None, 0.999)):
            train = getattr(spec, section)
            same = spec.model_copy(update={section: train.model_copy(update={field: default})})
            changed = spec.model_copy(update={section: train.model_copy(update={field: other})})
            assert field not in same.resolved()[section]
            assert same.section_hash(section) == spec.section_hash(section)
            assert changed.section_hash(section) != spec.section_hash(section)


def _pretrain(**options):
    store = tw.make_store(TRAIN, HELD, demos=2, context_demos=1)
    spec = tw.make_spec(TRAIN, HELD, steps=(2, 2, 2))
    spec = spec.model_copy(update={"pretrain": spec.pretrain.model_copy(update=options)})
    return spec, pretrain.run(StageContext(spec, store, "pretrain", _embodiment=tw.ToyEmbodiment()))


def test_pretrain_stride_one_trains_on_every_frame():
    spec, default = _pretrain()
    _, every = _pretrain(stride=1)
    s = spec.segments.stride
    assert s > 1
    # every frame vs every s-th frame of the same episodes
    assert every["segments"] > (s - 1) * default["segments"]
    assert every["episodes"] == default["episodes"]


def test_pretrain_shift_changes_the_trained_backbone_and_its_hash():
    spec, plain = _pretrain()
    shifted_spec, shifted = _pretrain(shift=2)
    assert spec.section_hash("pretrain") != shifted_spec.section_hash("pretrain")
    assert plain["loss_last"] != shifted["loss_last"]
