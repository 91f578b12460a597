"""The spec: defaults filled in, plugin options validated by their plugins, overrides, errors with paths."""

from __future__ import annotations

import pytest

from ravla.errors import RavlaError
from ravla.spec import load_spec

BASE = """
name: demo
embodiment: {kind: ur5e}
tasks: {train: [stack-box], held_out: [close-drawer]}
methods:
  - {name: vanilla, grounding: {kind: none}}
  - {name: ra-vla, grounding: {kind: pairwise, k: 1}, adherence: {weight: 0.1, margin: 0.01}}
  - {name: raea, grounding: {kind: concat}}
"""


def write(tmp_path, text: str = BASE):
    p = tmp_path / "spec.yaml"
    p.write_text(text)
    return p


def test_defaults_are_filled_in(tmp_path):
    spec = load_spec(write(tmp_path))
    r = spec.resolved()
    assert r["store"]["kind"] == "zarr" and r["store"]["root"] == "stores"
    assert r["segments"] == {"horizon": 16, "stride": 4}
    assert r["retriever"]["kind"] == "action-aware"
    assert r["methods"][1]["grounding"]["kind"] == "pairwise" and r["methods"][1]["grounding"]["k"] == 1
    assert r["methods"][0]["adherence"] is None
    assert r["head"]["denoising_steps"] == 4 and "prior" not in r["head"]
    # the prior is a per-method setting: RA-VLA (pairwise) starts at the retrieved mean, the baselines at N(0, I)
    assert [m["prior"] for m in r["methods"]] == [
        {"kind": "gaussian", "noise": 0.0},
        {"kind": "retrieved-mean", "noise": 0.0},
        {"kind": "gaussian", "noise": 0.0},
    ]
    assert all(m["velocity_scale"] == 1.0 for m in r["methods"])
    assert r["context"]["demos_per_task"] == 3
    assert "image_size" in r["embodiment"]  # the plugin's own defaults


def test_overrides_by_path_index_and_method_name(tmp_path):
    spec = load_spec(
        write(tmp_path),
        [
            "seed=7",
            "methods.ra-vla.grounding.k=4",
            "methods.0.name=plain",
            "evaluate.trials_per_task=3",
            "store.root=/tmp/elsewhere",
        ],
    )
    assert spec.seed == 7 and spec.method("ra-vla").grounding.options.k == 4
    assert spec.methods[0].name == "plain" and spec.evaluate.trials_per_task == 3
    assert spec.store.options.root == "/tmp/elsewhere"


def test_grounding_override_applies_to_every_method_that_has_the_option(tmp_path):
    spec = load_spec(write(tmp_path), ["grounding.k=2"])
    assert spec.method("ra-vla").grounding.options.k == 2
    assert spec.method("raea").grounding.options.k == 2


def test_section_hash_changes_only_with_its_sections(tmp_path):
    a = load_spec(write(tmp_path))
    b = load_spec(write(tmp_path), ["evaluate.trials_per_task=3"])
    assert a.section_hash("segments", "backbone") == b.section_hash("segments", "backbone")
    assert a.section_hash("evaluate") != b.section_hash("evaluate")


@pytest.mark.parametrize(
    "override,match",
    [
        (["retriever.hidden_size=3"], r"retriever.hidden_size: extra field not permitted"),
        (
            ["retriever.kind=action_aware"],
            r"retriever.kind: unknown retriever 'action_aware'; installed: .*action-aware",
        ),
        (["methods.ra-vla.grounding.k=many"], r"methods\[1\].grounding.k: Input should be a valid integer"),
        (["segments.horizon=8"], r"head.horizon \(16\) must equal segments.horizon \(8\)"),
        (["tasks.held_out=[stack-box]"], r"stack-box both in train and held_out"),
        (["methods.1.name=vanilla"], r"duplicate name\(s\) vanilla"),
        (["nonsense"], r"not of the form path=value"),
        (["evaluate.methods=[ra-vla, nope]"], r"evaluate.methods: unknown method\(s\) nope"),
        (["evaluate.context_demos=4"], r"evaluate.context_demos \(4\) exceeds context.demos_per_task \(3\)"),
    ],
)
def test_errors_name_the_field(tmp_path, override, match):
    with pytest.raises(RavlaError, match=match):
        load_spec(write(tmp_path), override)


def test_old_head_prior_names_the_new_option(tmp_path):
    for key in ("prior: retrieved-mean", "prior_noise: 1.0"):
        text = BASE + f"head: {{layers: 4, {key}}}\n"
        with pytest.raises(RavlaError, match=r"methods\[i\]\.prior"):
            load_spec(write(tmp_path, text))


def test_a_method_prior_and_velocity_scale_are_validated(tmp_path):
    text = BASE.replace(
        "{name: raea, grounding: {kind: concat}}",
        "{name: raea, grounding: {kind: concat}, prior: {kind: retrieved-mean, noise: 0.1}, velocity_scale: 0.5}",
    )
    m = load_spec(write(tmp_path, text)).method("raea")
    assert (m.prior.kind, m.prior.noise, m.velocity_scale) == ("retrieved-mean", 0.1, 0.5)
    assert "velocity_scale" not in m.fit_dump() and "name" not in m.fit_dump()  # sampling only: no re-fit
    with pytest.raises(RavlaError, match="prior"):
        load_spec(write(tmp_path, BASE.replace("{kind: concat}}", "{kind: concat}, prior: {kind: mean}}")))


def test_a_partial_training_section_keeps_that_stages_defaults(tmp_path):
    from ravla.spec import load_spec

    p = tmp_path / "s.yaml"
    p.write_text(
        "name: x\nembodiment: {kind: ur5e}\ntasks: {train: [stack-box]}\n"
        "fit_policy: {checkpoint_every: 100}\nfit_retriever: {steps: 5}\npretrain: {lr: 1.0e-3}\n"
    )
    s = load_spec(p)
    assert (s.fit_policy.steps, s.fit_policy.lr, s.fit_policy.checkpoint_every) == (2000, 1e-4, 100)
    assert (s.fit_retriever.steps, s.fit_retriever.batch_size, s.fit_retriever.lr) == (5, 256, 1e-4)
    assert (s.pretrain.steps, s.pretrain.lr) == (2000, 1e-3)


def test_evaluate_buffer_size_and_method_choice_change_only_the_evaluate_hash(tmp_path):
    base = load_spec(write(tmp_path))
    assert "context_demos" not in base.resolved()["evaluate"] and "methods" not in base.resolved()["evaluate"]
    cut = load_spec(write(tmp_path), ["evaluate.context_demos=1", "evaluate.methods=[ra-vla]"])
    assert cut.evaluate.context_demos == 1 and cut.evaluate.methods == ["ra-vla"]
    for sections in (("context",), ("methods",), ("fit_policy",), ("tasks",)):
        assert cut.section_hash(*sections) == base.section_hash(*sections)
    assert cut.section_hash("evaluate") != base.section_hash("evaluate")
