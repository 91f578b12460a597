"""The stage table ``ravla compose`` prints: each stage's summary as one short line, numbers rounded,
nothing cut off with "…"; encode, fit-retriever and fit-policy say what they did too. The summaries
are the ones a cut-down quickstart wrote to its manifests (floats as they came)."""

from __future__ import annotations

import re

import pytest

from ravla.stages.summary import line, num

CURVE = [{"step": 10, "loss": 1.815881}]
SUMMARIES = {
    "collect": {
        "episodes": 8,
        "frames": 1011,
        "added": {"close-drawer/context": 2, "open-drawer/train": 2, "press-button/train": 2, "push-to-mark/train": 2},
        "per_task": {"close-drawer/context": 2, "open-drawer/train": 2},
        "source_stats": {"open-drawer": {"kept": 2, "discarded": 1}, "close-drawer": {"kept": 2, "discarded": 0}},
        "total_planned": 8,
    },
    "pretrain": {
        "steps": 20,
        "loss_first": 2.10955810546875,
        "loss_last": 1.1634372472763062,
        "rel_last": 1.1634372472763062,
        "curve": CURVE,
        "segments": 194,
        "episodes": 6,
        "params": {"backbone": 430144, "head": 1067783},
    },
    "encode": {
        "train": {"segments": 194, "episodes": 6, "features": [48, 128], "tokens": [48, 128], "bytes": 6_514_020},
        "context": {"segments": 62, "episodes": 2, "features": [48, 128], "tokens": [48, 128], "bytes": 2_081_700},
    },
    "fit-retriever": {
        "default": {
            "kind": "action-aware",
            "pairs": 194,
            "alignment_untrained": {"close-drawer": 0.1111},
            "steps": 20,
            "loss_first": 3.536707043647766,
            "loss_last": 2.6605037450790405,
            "curve": CURVE,
            "train_segments": 194,
            "alignment": {"close-drawer": 0.4444},
            "context_segments": 62,
        }
    },
    "fit-policy": {
        "vanilla": {"grounding": "none", "k": 0, "reused": "pretrain", "steps": 0},
        "ricl-r": {
            "grounding": "ricl",
            "k": 1,
            "samples": 194,
            "grounding_distance_scale": 0.05307004973292351,
            "interpolation": {"n": 194, "median": 0.8187317252159119},
            "steps": 20,
            "loss_first": 32.993303298950195,
            "loss_last": 53.24480724334717,
            "executed_last": 0.5420139133930206,
            "curve": CURVE,
        },
        "ra-vla": {
            "grounding": "pairwise",
            "k": 1,
            "steps": 20,
            "loss_first": 1.700783908367157,
            "loss_last": 0.9479980766773224,
            "hinge_share": 0.05,
            "curve": CURVE,
        },
        "replay": {"grounding": "replay", "k": 1, "reused": "pretrain", "steps": 0},
    },
    "evaluate": {
        "trials_per_method": 6,
        "expert": "1.000",
        "random": "0.167",
        "vanilla": "0.000",
        "ricl-r": "0.000 (S_ctx 0.897)",
        "ra-vla": "0.333 (S_ctx 0.859)",
        "replay": "0.500 (S_ctx 0.791)",
    },
    "report": {"methods": 6, "tasks": 1, "videos": 6, "report": "stores/quickstart/report/report.md", "table": "| M |"},
}
EXPECTED = {
    "collect": "8 episodes, 1011 frames (8 new), 1 failed demonstration discarded",
    "pretrain": "20 steps on 194 segments (6 episodes), loss 2.11 → 1.16",
    "encode": "train 194 segments (6 episodes), context 62 (2 episodes), 8.6 MB",
    "fit-retriever": "default: 20 steps, loss 3.54 → 2.66, held-out alignment 0.111 → 0.444",
    "fit-policy": "20 steps: ricl-r loss 33 → 53.2, ra-vla loss 1.7 → 0.948; vanilla, replay: pretrain's head",
    "evaluate": "6 trials per method, success: expert 100%, random 17%, vanilla 0%, ricl-r 0%, ra-vla 33%, replay 50%",
    "report": "6 methods on 1 task, 6 videos: stores/quickstart/report/report.md",
}


@pytest.mark.parametrize("stage", list(SUMMARIES))
def test_each_stage_s_summary_is_one_short_rounded_line(stage):
    text = line(stage, SUMMARIES[stage])
    assert text == EXPECTED[stage]
    assert "\n" not in text and "…" not in text and "=" not in text and len(text) <= 110
    assert not re.search(r"\d\.\d{4,}", text)  # no 1.4570011893908184


def test_a_kept_retriever_and_kept_heads_say_so():
    kept = {"default": {**SUMMARIES["fit-retriever"]["default"], "reused": True}}
    assert line("fit-retriever", kept).startswith("default (kept): 20 steps, loss 3.54 → 2.66")
    fp = {"ra-vla": {"steps": 20, "loss_first": 1.7, "loss_last": 0.9, "kept": "ra-vla"}, "vanilla": {"steps": 0}}
    assert line("fit-policy", fp) == "vanilla: no training; ra-vla: kept (up to date)"


def test_a_frozen_backbone_s_cache_and_a_resume_show_in_pretrain_s_line():
    s = {**SUMMARIES["pretrain"], "resumed_from": 8}
    s["cache"] = {"samples": 194, "tokens": [48, 128], "features": [48, 128], "bytes_per_sample": 49_536}
    assert line("pretrain", s) == (
        "20 steps on 194 segments (6 episodes), loss 2.11 → 1.16, frozen backbone's outputs cached (9.61 MB), "
        "resumed at step 8"
    )
    s["cache"] = {**s["cache"], "reused": True, "views": 4}  # kept from an earlier pretrain run
    assert "frozen backbone's 4 views reused (9.61 MB)" in line("pretrain", s)


def test_a_summary_of_another_shape_falls_back_to_its_scalars_rounded():
    assert line("pretrain", {"steps": 3, "loss_last": 1.4570011893908184}) == "steps 3, loss_last 1.46"
    assert line("evaluate", {}) == ""
    assert [num(x) for x in (1.4570011893908184, 0.053070049, 32.99, 1234.56, 7, 2.0)] == [
        "1.46",
        "0.0531",
        "33",
        "1235",
        "7",
        "2",
    ]
