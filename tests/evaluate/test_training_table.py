"""The report's training table says what its hinge share counts: steps for the batch hinge (one
hinge per batch), samples for the per-sample hinge (adherence.hinge: sample)."""

from __future__ import annotations

from ravla.evaluate.report import training_table


def _record(**extra):
    return {"steps": 100, "loss_last": 0.5, "rel_last": 0.4, "irrel_last": 0.6, "adherence": True, **extra}


def test_the_hinge_share_names_steps_or_samples_by_the_methods_hinge():
    text = training_table(
        {
            "ra-vla": _record(hinge="batch", hinge_share=0.024),
            "ra-vla-sample": _record(hinge="sample", hinge_share=0.31),
            "vanilla-ish": {"steps": 100, "loss_last": 0.5},
        }
    )
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ")}
    assert "hinge active (all steps)" in rows["Method"]
    assert "0.024 of steps" in rows["ra-vla"]
    assert "0.310 of samples" in rows["ra-vla-sample"]
    assert rows["vanilla-ish"].rstrip().endswith("| – |")


def test_a_record_made_before_the_hinge_was_recorded_reads_as_the_batch_hinge():
    text = training_table({"ra-vla": _record(hinge_share=0.5)})
    assert "0.500 of steps" in text
