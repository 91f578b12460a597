"""The shipped specs validate and name tasks the UR5e twin has, without leaking held-out tasks."""

from pathlib import Path

import pytest

from ravla.embodiment import resolve_tasks
from ravla.registry import registry
from ravla.spec import load_spec

CONFIGS = Path(__file__).parents[2] / "configs"
SPECS = ["quickstart.yaml", "ur5e-leave-one-out.yaml", "ur5e-table1.yaml", "ur5e-sizes.yaml", "ur5e-frozen-table1.yaml"]


@pytest.mark.parametrize("name", SPECS)
def test_spec_validates_and_its_tasks_exist(name):
    spec = load_spec(CONFIGS / name)
    emb = registry().build("embodiments", spec.embodiment)
    train = resolve_tasks(emb, spec.tasks.train, where="tasks.train")
    held = resolve_tasks(emb, spec.tasks.held_out, where="tasks.held_out")
    assert held and train and not set(train) & set(held)
    assert spec.methods


def test_leave_one_out_folds_by_override():
    for t in ("stack-box", "throw-trash", "close-drawer", "press-pedal"):
        spec = load_spec(
            CONFIGS / "ur5e-leave-one-out.yaml",
            [f"name=ur5e-loo-{t}", f"tasks.train=[loo-{t}-train]", f"tasks.held_out=[loo-{t}-heldout]"]
            + ([] if t == "stack-box" else ["tasks.in_distribution=[stack-box]"]),
        )
        emb = registry().build("embodiments", spec.embodiment)
        assert resolve_tasks(emb, spec.tasks.held_out, where="h") == [t]
        train = resolve_tasks(emb, spec.tasks.train, where="t")
        assert t not in train and len(train) >= 3 + 8
        # the in-distribution row is a pick task the fold trains on (the file's comment says how to override it)
        in_dist = resolve_tasks(emb, spec.tasks.in_distribution, where="i")
        assert in_dist and set(in_dist) <= set(train) & {"stack-box", "throw-trash"}
        # table 2's methods and the replay reference
        assert [m.name for m in spec.methods] == ["vanilla", "raea", "ricl-r", "ra-vla", "replay"]
        assert spec.context.demos_per_task == 4 and spec.evaluate.trials_per_task >= 12


@pytest.mark.parametrize("name", ["ur5e-table1.yaml", "ur5e-frozen-table1.yaml", "ur5e-frozen-sizing.yaml"])
def test_the_table_one_configs_run_on_the_frozen_pretrained_backbone(name):
    spec = load_spec(CONFIGS / name)
    assert spec.backbone.kind == "efficientnet-lite0"
    assert registry().get("backbones", spec.backbone.kind).frozen


def test_the_frozen_table_has_table_threes_rows_and_shares_the_sizing_runs_training():
    spec = load_spec(CONFIGS / "ur5e-frozen-table1.yaml")
    sizing = load_spec(CONFIGS / "ur5e-frozen-sizing.yaml")
    hinge = {m.name: (m.adherence.weight, m.adherence.hinge) for m in spec.methods if m.adherence is not None}
    assert hinge == {"ra-vla": (0.1, "batch"), "ra-vla-no-adhere": (0.0, "batch"), "ra-vla-sample": (0.1, "sample")}
    assert spec.context.demos_per_task == 4 and spec.evaluate.trials_per_task >= 20
    assert spec.evaluate.random_reference and spec.evaluate.expert_reference
    for section in ("source", "segments", "backbone", "head", "pretrain", "embodiment"):
        assert spec.section_hash(section) == sizing.section_hash(section), section
