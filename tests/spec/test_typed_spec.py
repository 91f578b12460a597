"""The spec as a typed pydantic model of its plugins, and its JSON schema (issue 17 item 6).

Each plugin section is a discriminated union on ``kind`` of the installed kinds; the shipped configs
must resolve to exactly what the hand-resolved spec made of them (tests/spec/data/resolved-configs.json,
recorded before the change by tests/spec/data/record_resolved.py), so no store re-runs a stage."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
import yaml

from ravla.errors import RavlaError
from ravla.registry import SINGULAR, registry
from ravla.spec import PLUGIN_SECTIONS, Spec, load_spec, section_models, spec_from_dict

ROOT = Path(__file__).parents[2]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
GOLDEN = json.loads((Path(__file__).parent / "data" / "resolved-configs.json").read_text())["configs"]


def test_every_config_is_recorded():
    assert sorted(GOLDEN) == [p.name for p in CONFIGS] and len(CONFIGS) >= 10


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_a_config_resolves_and_hashes_as_before(path):
    spec = load_spec(path)
    golden = GOLDEN[path.name]
    assert spec.resolved() == golden["resolved"]
    assert {k: spec.section_hash(k) for k in golden["resolved"]} == golden["section_hash"]
    assert {m.name: m.fit_dump() for m in spec.methods} == golden["fit_dump"]


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_a_resolved_spec_validates_to_itself(path):
    spec = load_spec(path)
    again = Spec.model_validate(spec.resolved())
    assert again == spec
    sections = list(Spec.model_fields)
    assert again.section_hash(*sections) == spec.section_hash(*sections)
    assert json.loads(again.model_dump_json()) == spec.resolved()


def test_options_are_the_plugins_own_model():
    spec = load_spec(ROOT / "configs" / "ur5e-table1.yaml")
    reg = registry()
    for section, (group, _) in PLUGIN_SECTIONS.items():
        ps = getattr(spec, section)
        assert type(ps.options) is reg.get(group, ps.kind).Options, section
    visual = spec.method("raea-visual")
    assert type(visual.retriever.options) is reg.get("retrievers", "visual").Options
    assert type(visual.grounding.options) is reg.get("grounding", "concat").Options
    assert visual.grounding.options.k == 1 and spec.retriever.options.hidden == 128


def test_each_groups_union_has_every_installed_kind_with_kind_as_a_literal():
    for group in SINGULAR:
        models = section_models(group)
        loaded = [i.kind for i in registry().info(group) if i.plugin is not None]
        assert sorted(models) == loaded, group
        for kind, model in models.items():
            assert issubclass(model, registry().get(group, kind).Options)
            assert model.model_json_schema()["properties"]["kind"]["const"] == kind


def test_the_unions_are_rebuilt_from_a_new_registry(tmp_path, monkeypatch):
    import ravla.registry
    from ravla.registry import Registry
    from ravla.spec import spec_json_schema

    def mapping(schema: dict) -> list[str]:
        return sorted(schema["properties"]["retriever"]["discriminator"]["mapping"])

    assert mapping(spec_json_schema()) == ["action-aware", "siglip2", "visual"]
    fewer = Registry()
    fewer._entry_points("retrievers")
    del fewer._plugins["retrievers"]["visual"]  # as if its distribution were uninstalled
    monkeypatch.setattr(ravla.registry, "_registry", fewer)
    schema = spec_json_schema()
    assert mapping(schema) == ["action-aware", "siglip2"]
    method_retriever = schema["$defs"]["MethodSpec"]["properties"]["retriever"]["anyOf"][0]  # or null
    assert sorted(method_retriever["discriminator"]["mapping"]) == ["action-aware", "siglip2"]
    p = tmp_path / "s.yaml"
    p.write_text("name: x\nembodiment: {kind: ur5e}\nretriever: {kind: visual}\n")
    unknown = r"retriever.kind: unknown retriever 'visual'; installed: action-aware, siglip2$"
    with pytest.raises(RavlaError, match=unknown):
        load_spec(p)
    assert load_spec(p, ["retriever.kind=action-aware"]).retriever.kind == "action-aware"
    monkeypatch.undo()
    assert load_spec(p).retriever.kind == "visual" and mapping(spec_json_schema())[-1] == "visual"


def test_the_typed_model_itself_names_the_installed_kinds():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=r"unknown retriever 'nope'; installed: action-aware, "):
        Spec.model_validate({"name": "x", "embodiment": {"kind": "ur5e"}, "retriever": {"kind": "nope"}})


@pytest.mark.parametrize(
    "section,match",
    [
        ("store: zarr", r"s.yaml: store: expected a mapping with 'kind', got str"),
        ("store: {kind: 3}", r"store.kind: 'kind' must be a string, got 3"),
        ("store: {root: x}", r"store: missing 'kind'; installed: memory, zarr"),
        (
            "methods: [{name: a, grounding: {kind: ricl, lambda_w: x}}]",
            r"methods\[0\].grounding.lambda_w: Input should",
        ),
        (
            "methods: [{name: a, grounding: {kind: none}, retriever: {kind: visual, k: 1}}]",
            r"methods\[0\].retriever.k: extra field not permitted",
        ),
        (
            "methods: [{name: a, grounding: {kind: concat, lambda_w: 1.0}}]",
            r"methods\[0\].grounding.lambda_w: extra field not permitted",
        ),  # RICL's option, not concat's
        ("methods: [{name: a, grounding: {kind: pairwise}, prior: {kind: mean}}]", r"methods\[0\].prior.kind: Input"),
    ],
)
def test_errors_name_the_path_without_the_kind(tmp_path, section, match):
    p = tmp_path / "s.yaml"
    p.write_text(f"name: x\nembodiment: {{kind: ur5e}}\n{section}\n")
    with pytest.raises(RavlaError, match=match):
        load_spec(p)


def test_a_spec_from_a_dict_refuses_a_section_object_of_another_shape():
    with pytest.raises(RavlaError, match=r"spec: backbone: expected a mapping with 'kind', got list"):
        spec_from_dict({"name": "x", "embodiment": {"kind": "ur5e"}, "backbone": ["tiny"]})


def test_overrides_extend_absent_sections_and_reach_every_grounding(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text(
        "name: x\nembodiment: {kind: ur5e}\n"
        "methods: [{name: a, grounding: {kind: pairwise}}, {name: b, grounding: {kind: none}}]\n"
    )
    spec = load_spec(
        p, ["store.root=elsewhere", "grounding.k=4", "methods.b.retriever={kind: visual}", "embodiment.image_size=64"]
    )
    assert spec.store.kind == "zarr" and spec.store.options.root == "elsewhere"
    assert spec.method("a").grounding.options.k == 4
    assert spec.method("b").retriever.kind == "visual" and spec.embodiment.options.image_size == 64


# --- the JSON schema -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def schema() -> dict:
    r = subprocess.run([sys.executable, "-m", "ravla.cli", "schema"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def validator(schema):
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_config_validates_against_the_schema(validator, path):
    errors = [
        f"{'.'.join(map(str, e.absolute_path))}: {e.message}"
        for e in validator.iter_errors(yaml.safe_load(path.read_text()))
    ]
    assert errors == []


def test_the_schema_has_every_installed_kind_discriminated_on_kind(schema):
    props = schema["properties"]
    for section, (group, _) in PLUGIN_SECTIONS.items():
        d = props[section]["discriminator"]
        assert d["propertyName"] == "kind" and sorted(d["mapping"]) == sorted(section_models(group)), section
    method = schema["$defs"]["MethodSpec"]["properties"]
    assert sorted(method["grounding"]["discriminator"]["mapping"]) == ["concat", "none", "pairwise", "replay", "ricl"]
    ricl = schema["$defs"]["GroundingRicl"]
    assert list(ricl["properties"])[0] == "kind" and ricl["properties"]["max_weight"]["default"] == 0.95
    assert props["store"]["default"] == {"kind": "zarr"} and "default" not in props["embodiment"]
    assert schema["required"] == ["name"]


QUICKSTART = yaml.safe_load((ROOT / "configs" / "quickstart.yaml").read_text())


@pytest.mark.parametrize(
    "change,where",
    [
        ({"retriever": {"kind": "action-aware", "hidden": "big"}}, "retriever"),  # wrong option type
        ({"retriever": {"kind": "action_aware"}}, "retriever"),  # unknown kind
        ({"store": {"kind": "zarr", "chunk_size": 4}}, "store"),  # unknown option
        ({"store": {"root": "x"}}, "store"),  # no kind
        ({"methods": [{"name": "a", "grounding": {"kind": "concat", "lambda_w": 1.0}}]}, "methods.0.grounding"),
        ({"methods": [{"name": "a", "grounding": {"kind": "pairwise", "k": 1.5}}]}, "methods.0.grounding"),
        ({"head": {"prior": "retrieved-mean"}}, "head"),
        ({"retriver": {"kind": "visual"}}, ""),
    ],
)
def test_a_wrong_config_fails_the_schema_and_the_spec_alike(validator, tmp_path, change, where):
    bad = {**QUICKSTART, **change}
    errors = list(validator.iter_errors(bad))
    assert errors and any(".".join(map(str, e.absolute_path)) == where for e in errors), [
        (list(e.absolute_path), e.message) for e in errors
    ]
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(bad))
    with pytest.raises(RavlaError):
        load_spec(p)
