"""The stage runner: manifests, skip when nothing changed, --force, --until, and no leaks."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ravla
from ravla.errors import RavlaError
from ravla.stages.context import StageContext

SPEC = """
name: runner
store: {{kind: zarr, root: {root}}}
embodiment: {{kind: ur5e, image_size: 32}}
tasks: {{train: [{train}], held_out: [{held}]}}
source: {{kind: scripted, demos_per_task: 1}}
context: {{demos_per_task: 1}}
"""


def load(tmp_path, train="stack-box", held="close-drawer", overrides=()):
    p = tmp_path / "spec.yaml"
    p.write_text(SPEC.format(root=tmp_path / "stores", train=train, held=held))
    return ravla.load_spec(p, list(overrides))


@pytest.mark.slow
def test_collect_runs_once_then_skips_until_its_sections_change(tmp_path):
    spec = load(tmp_path)
    first = ravla.compose(spec, until="collect")
    assert [(r.name, r.status) for r in first] == [("collect", "ran")]
    manifest = json.loads((tmp_path / "stores/runner/collect/manifest.json").read_text())
    assert manifest["summary"]["per_task"] == {"close-drawer/context": 1, "stack-box/train": 1}
    assert set(manifest["sections"]) >= {"embodiment", "tasks", "source", "context"}
    again = ravla.compose(spec, until="collect")
    assert [(r.name, r.status) for r in again] == [("collect", "skipped")]
    forced = ravla.compose(spec, until="collect", force=["collect"])
    assert forced[0].status == "ran" and forced[0].summary["added"] == {}  # nothing duplicated
    more = ravla.compose(load(tmp_path, overrides=["context.demos_per_task=2"]), until="collect")
    assert more[0].status == "ran" and more[0].summary["added"] == {"close-drawer/context": 1}
    store = ravla.open_store(spec)
    seeds = sorted(m.seed for m in store.episodes.metas() if m.split == "context")
    assert len(seeds) == 2 and seeds[0] >= 10_000  # context seeds are disjoint from training seeds
    assert store.manifest()["normalization"]["action"]["mean"]
    # evaluation-independent sections do not invalidate collect
    assert (
        ravla.compose(
            load(tmp_path, overrides=["context.demos_per_task=2", "evaluate.trials_per_task=2"]), until="collect"
        )[0].status
        == "skipped"
    )


@pytest.mark.slow
def test_parallel_collect_stores_what_serial_collect_stores(tmp_path):
    def collect(sub, workers):
        (tmp_path / sub).mkdir()
        spec = load(
            tmp_path / sub,
            train="stack-box, press-button",
            overrides=["source.demos_per_task=2", f"collect.workers={workers}"],
        )
        ravla.compose(spec, until="collect")
        return ravla.open_store(spec), spec

    (serial, s1), (parallel, s2) = collect("one", 1), collect("two", 2)
    assert s1.section_hash("seed", "embodiment", "tasks", "source", "context") == s2.section_hash(
        "seed", "embodiment", "tasks", "source", "context"
    )
    a, b = serial.episodes, parallel.episodes
    assert len(a) == len(b) == 5
    assert [(m.task, m.split, m.seed) for m in a.metas()] == [(m.task, m.split, m.seed) for m in b.metas()]
    for i in range(len(a)):
        ea, eb = a.get(i), b.get(i)
        assert set(ea.data) == set(eb.data)
        for k in ea.data:
            assert np.array_equal(ea.data[k], eb.data[k]), (i, k)
    summary = json.loads((tmp_path / "two/stores/runner/collect/manifest.json").read_text())["summary"]
    assert summary["source_stats"]["stack-box"]["kept"] == 2


def test_unknown_stage_names_the_choices(tmp_path):
    spec = load(tmp_path)
    with pytest.raises(RavlaError, match="unknown stage 'train'; stages: collect, pretrain"):
        ravla.compose(spec, until="train")


def test_a_held_out_task_in_training_data_is_refused(tmp_path):
    spec = load(tmp_path, train="paper-four", held="close-drawer")
    with pytest.raises(RavlaError, match="close-drawer also in the training tasks"):
        ravla.compose(spec, until="collect")
    ctx = StageContext(load(tmp_path), ravla.open_store(load(tmp_path)), "pretrain")
    with pytest.raises(RavlaError, match="held-out task\\(s\\) close-drawer in the input of training stage 'pretrain'"):
        ctx.check_no_leak(["stack-box", "close-drawer"])


def test_a_new_embodiment_data_version_reruns_collect_and_refuses_the_old_episodes(tmp_path, monkeypatch):
    from ravla.registry import registry
    from ravla.runner import STAGES, _input_hash, _stage_hash

    spec = load(tmp_path, train="press-button", held="press-pedal", overrides=["source.render=false"])
    ravla.compose(spec, until="collect")
    store = ravla.open_store(spec)
    before = {s.name: _stage_hash(spec, s, _input_hash(spec, store, s)) for s in STAGES}
    n = len(store.episodes)
    current = registry().get("embodiments", "ur5e").data_version
    monkeypatch.setattr(registry().get("embodiments", "ur5e"), "data_version", "99")
    after = {s.name: _stage_hash(spec, s, _input_hash(spec, store, s)) for s in STAGES}
    # the stages that read the embodiment no longer match; the others only through their inputs
    reading = {"collect", "pretrain", "evaluate"}
    assert {k for k in reading if before[k] != after[k]} == reading
    assert before["fit-retriever"] == after["fit-retriever"] and before["report"] == after["report"]
    with pytest.raises(RavlaError, match=f"made by ur5e data version {current}, this ur5e is data version 99"):
        ravla.compose(spec, until="collect")
    assert len(ravla.open_store(spec).episodes) == n  # nothing stored was touched


@pytest.mark.slow
def test_a_store_of_the_version_2_twin_is_refused_in_one_line(tmp_path, monkeypatch):
    """Version 3 (contact tasks that chance does not solve) changed what a demonstration is: episodes
    collected by the version-2 twin are refused, not mixed with new ones."""
    from ravla.registry import registry

    ur5e = registry().get("embodiments", "ur5e")
    assert ur5e.data_version == "3"
    spec = load(tmp_path, train="press-button", held="press-pedal", overrides=["source.render=false"])
    with monkeypatch.context() as m:
        m.setattr(ur5e, "data_version", "2")
        ravla.compose(spec, until="collect")
    n = len(ravla.open_store(spec).episodes)
    with pytest.raises(RavlaError, match="made by ur5e data version 2, this ur5e is data version 3 ") as e:
        ravla.compose(spec, until="collect")
    assert "\n" not in str(e.value)
    assert len(ravla.open_store(spec).episodes) == n


def test_the_store_layout_names_the_stages_the_runner_runs():
    """store.base.STAGE_DIRS (the store's stage directories, what the store layer may know) is
    ravla.stages.STAGE_NAMES, in the same order."""
    from ravla.stages import STAGE_NAMES
    from ravla.store.base import STAGE_DIRS

    assert STAGE_DIRS == STAGE_NAMES


def test_ravla_compose_is_the_api_function_after_the_runner_is_imported():
    import ravla.runner  # noqa: F401  (importing the runner leaves the API function in place)

    assert callable(ravla.compose) and ravla.compose.__module__ == "ravla"


PRETRAIN_SPEC = (
    SPEC
    + """
backbone: {{kind: tiny, token_dim: 16, dim: 16, heads: 2, layers: 1, resize: 16, grid: 2}}
head: {{layers: 2, hidden: 16, heads: 2, horizon: 16, denoising_steps: 2}}
pretrain: {{steps: 2, batch_size: 4, threads: 1}}
"""
)


@pytest.mark.slow
def test_pretrain_is_kept_when_collect_changes_but_its_train_episodes_do_not(tmp_path):
    """Another held-out task or a larger N re-runs collect; the backbone, trained on the same train
    episodes with the same normalisation, is not trained again. Another training task is."""

    def spec(held="close-drawer", train="stack-box", more=()):
        p = tmp_path / "spec.yaml"
        p.write_text(PRETRAIN_SPEC.format(root=tmp_path / "stores", train=train, held=held))
        return ravla.load_spec(p, list(more))

    def statuses(s):
        return [(r.name, r.status) for r in ravla.compose(s, until="pretrain")]

    assert statuses(spec()) == [("collect", "ran"), ("pretrain", "ran")]
    head = tmp_path / "stores/runner/pretrain/head.safetensors"
    before = head.read_bytes()
    assert statuses(spec(held="close-drawer, press-pedal")) == [("collect", "ran"), ("pretrain", "skipped")]
    assert statuses(spec(held="close-drawer, press-pedal", more=["context.demos_per_task=2"])) == [
        ("collect", "ran"),
        ("pretrain", "skipped"),
    ]
    assert head.read_bytes() == before
    # its own sections still count, and so do other training episodes
    assert statuses(spec(held="close-drawer, press-pedal", more=["pretrain.steps=3"]))[1] == ("pretrain", "ran")
    assert statuses(
        spec(held="close-drawer, press-pedal", train="stack-box, throw-trash", more=["pretrain.steps=3"])
    ) == [
        ("collect", "ran"),
        ("pretrain", "ran"),
    ]


@pytest.mark.slow
def test_compose_reruns_a_stage_whose_checkpoint_changed_and_refuses_damaged_episodes(tmp_path, caplog):
    """What compose skips it checks: a byte flipped in a checkpoint makes that stage run again (saying
    which file), one flipped in an episode chunk refuses the store before any stage runs."""
    import logging
    import subprocess
    import sys

    p = tmp_path / "spec.yaml"
    p.write_text(PRETRAIN_SPEC.format(root=tmp_path / "stores", train="stack-box", held="close-drawer"))
    spec = ravla.load_spec(p, [])

    def statuses():
        return [(r.name, r.status) for r in ravla.compose(spec, until="pretrain")]

    assert statuses() == [("collect", "ran"), ("pretrain", "ran")]
    assert statuses() == [("collect", "skipped"), ("pretrain", "skipped")]
    head = tmp_path / "stores/runner/pretrain/head.safetensors"
    good = head.read_bytes()
    data = bytearray(good)
    data[-5] ^= 0x10
    head.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="ravla.runner"):
        assert statuses() == [("collect", "skipped"), ("pretrain", "ran")]
    assert "pretrain/head.safetensors: hash mismatch" in caplog.text and "running pretrain again" in caplog.text
    assert head.read_bytes() == good  # seeded: the re-run wrote what the first run did
    # an episode chunk: nothing can re-make it, so nothing runs
    chunk = sorted((tmp_path / "stores/runner/episodes.zarr/data/action/c").rglob("*"))
    chunk = [c for c in chunk if c.is_file()][0]
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    chunk.write_bytes(bytes(raw))
    with pytest.raises(RavlaError, match=r"episode \d+ \(.*\) (no longer matches its content hash|is unreadable)"):
        ravla.compose(spec, until="pretrain")
    r = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "compose", str(p), "--until", "pretrain"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "ravla buffer verify" in r.stderr
