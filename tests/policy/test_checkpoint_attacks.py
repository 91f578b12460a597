"""Checkpoints are artifacts: a byte-flipped, re-written, stale or old-format checkpoint is refused by
load_policy, ravla serve and ravla buffer verify, naming the file; a stage's outputs appear only with
its manifest; encode refuses tampered episodes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

sys.path.insert(0, str(Path(__file__).parent))
import artifact_world as aw  # noqa: E402

from ravla.errors import RavlaError  # noqa: E402
from ravla.policy import checkpoint  # noqa: E402
from ravla.policy.load import load_policy  # noqa: E402
from ravla.store import open_store  # noqa: E402

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(300)
RAVLA = [sys.executable, "-m", "ravla.cli"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("artifacts")
    store = aw.make_store(root)
    aw.run(store, aw.spec())
    return root / "toy"


def ravla_cli(*args, env=None):
    return subprocess.run(
        RAVLA + [str(a) for a in args],
        capture_output=True,
        text=True,
        timeout=240,
        env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})},
    )


def test_stage_outputs_are_safetensors_listed_with_their_hashes_in_the_manifest(trained):
    store = open_store(trained)
    for stage, names in (
        ("pretrain", {"backbone", "head"}),
        ("fit-retriever", {"default"}),
        ("fit-policy", {"vanilla", "ra-vla", "raea"}),
    ):
        d = store.stage_dir(stage)
        m = json.loads((d / "manifest.json").read_text())
        assert {f"{n}.safetensors" for n in names} <= set(m["files"])
        for rel, rec in m["files"].items():
            assert checkpoint.file_sha256(d / rel) == rec["sha256"], rel
        assert not list(d.glob("*.pt"))
    pre = json.loads((store.stage_dir("pretrain") / "manifest.json").read_text())
    assert pre["episodes"]["ids"] == store.episodes.select(split="train")
    ra = checkpoint.load(store.stage_dir("fit-policy") / "ra-vla.safetensors")
    bb = store.stage_dir("pretrain") / "backbone.safetensors"
    assert ra["inputs"]["pretrain/backbone.safetensors"] == checkpoint.file_sha256(bb)
    assert ra["inputs"]["buffer:train"] == store.buffer_digest("train")
    assert not list(trained.glob(".*.partial")) and not list(trained.glob(".*.old"))


@pytest.mark.parametrize(
    "target, offset",
    [
        ("fit-policy/ra-vla.safetensors", -5),  # a weight's byte
        ("fit-policy/ra-vla.safetensors", 40),  # the header
        ("pretrain/backbone.safetensors", -7),
    ],
)
def test_a_byte_flipped_checkpoint_is_refused_by_load_verify_and_serve(trained, tmp_path, target, offset):
    store = aw.copy(trained, tmp_path / "toy")
    before = load_policy(store, "ra-vla").infer(aw.obs_of(store))["actions"]
    aw.flip(tmp_path / "toy" / target, offset)
    with pytest.raises(RavlaError) as exc:
        load_policy(store, "ra-vla")
    assert target in str(exc.value)
    problems = store.verify()
    assert any(target in p for p in problems), problems
    r = ravla_cli("buffer", "verify", tmp_path / "toy")
    assert r.returncode == 2 and target in r.stderr
    r = ravla_cli("serve", tmp_path / "toy", "--method", "ra-vla", "--port", "0")
    assert r.returncode == 2 and target in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert np.isfinite(before).all()


def test_a_rewritten_checkpoint_that_checks_itself_is_refused_by_its_manifest(trained, tmp_path):
    store = aw.copy(trained, tmp_path / "toy")
    path = store.stage_dir("fit-policy") / "ra-vla.safetensors"
    payload = checkpoint.load(path)
    payload.pop("format")
    payload["state"] = {k: v * 1.01 if v.is_floating_point() else v for k, v in payload["state"].items()}
    checkpoint.save(path, payload)  # a well-formed file with its own hash right: only the manifest knows
    assert checkpoint.load(path)["state"]
    with pytest.raises(
        RavlaError,
        match=r"fit-policy/ra-vla.safetensors: content .* is not what the fit-policy "
        r"stage wrote",
    ):
        load_policy(store, "ra-vla")
    assert any("fit-policy/ra-vla.safetensors: hash mismatch" in p for p in store.verify())


def test_a_deleted_stage_manifest_leaves_nothing_loadable_and_verify_names_it(trained, tmp_path):
    """Outputs count only with their manifest: without it, swapped checkpoints would serve one method's
    weights under another's name."""
    store = aw.copy(trained, tmp_path / "toy")
    fp = store.stage_dir("fit-policy")
    (fp / "manifest.json").unlink()
    a, b = fp / "ra-vla.safetensors", fp / "raea.safetensors"
    a_bytes, b_bytes = a.read_bytes(), b.read_bytes()
    a.write_bytes(b_bytes)
    b.write_bytes(a_bytes)
    with pytest.raises(RavlaError, match=r"fit-policy: the fit-policy stage has no manifest.json"):
        load_policy(store, "ra-vla")
    assert any("the fit-policy stage has no manifest.json" in p for p in store.verify())
    r = ravla_cli("buffer", "verify", tmp_path / "toy")
    assert r.returncode == 2 and "fit-policy stage has no manifest.json" in r.stderr, r.stderr
    r = ravla_cli("serve", tmp_path / "toy", "--method", "ra-vla", "--port", "0")
    assert r.returncode == 2 and "no manifest.json" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_checkpoint_in_the_old_pickled_format_says_which_stage_to_rerun(trained, tmp_path):
    store = aw.copy(trained, tmp_path / "toy")
    fp = store.stage_dir("fit-policy")
    (fp / "ra-vla.safetensors").unlink()
    torch.save({"format": "ravla-checkpoint/1", "state": {}}, fp / "ra-vla.pt")
    with pytest.raises(
        RavlaError,
        match=r"ra-vla.pt: checkpoint of the old pickled format.*"
        r"ravla compose --force fit-policy SPEC",
    ):
        load_policy(store, "ra-vla")
    assert any("ra-vla.pt" in p and "--force fit-policy" in p for p in store.verify())


def test_normalisation_changed_in_the_manifest_is_named_by_verify(trained, tmp_path):
    store = aw.copy(trained, tmp_path / "toy")
    assert store.verify() == []
    m = json.loads((tmp_path / "toy" / "manifest.json").read_text())
    m["normalization"]["action"]["mean"][0] += 0.5
    (tmp_path / "toy" / "manifest.json").write_text(json.dumps(m))
    problems = open_store(tmp_path / "toy").verify()
    assert any("pretrain/backbone.safetensors: its normalisation statistics differ" in p for p in problems), problems
    assert any("fit-policy/ra-vla.safetensors" in p for p in problems)


def test_a_stale_method_checkpoint_after_a_killed_rerun_is_refused_not_served(trained, tmp_path):
    """A re-run with another pretrain (new backbone) is SIGKILLed inside fit-policy: the old
    fit-policy outputs, trained on the previous backbone, stay with their manifest — and are refused."""
    path = tmp_path / "toy"
    store = aw.copy(trained, path)
    old_manifest = (store.stage_dir("fit-policy") / "manifest.json").read_text()
    aw.run(store, aw.spec(pretrain_steps=3), stages=("pretrain", "encode", "fit-retriever"))
    script = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})
        import torch; torch.set_num_threads(1)
        import artifact_world as aw
        from ravla.store import open_store
        aw.run(open_store({str(path)!r}), aw.spec(pretrain_steps=3, fit_policy_steps=100_000), stages=("fit-policy",))
    """)
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    partial = path / ".fit-policy.partial"
    deadline = time.monotonic() + 200
    while not (partial / "vanilla.safetensors").is_file():  # a method written, the next one training
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert (store.stage_dir("fit-policy") / "manifest.json").read_text() == old_manifest  # nothing swapped in
    with pytest.raises(
        RavlaError,
        match=r"fit-policy/ra-vla.safetensors: was made from another "
        r"pretrain/backbone.safetensors .* stale",
    ):
        load_policy(store, "ra-vla")
    assert any(
        "fit-policy/ra-vla.safetensors: made from another pretrain/backbone.safetensors" in p for p in store.verify()
    )
    r = ravla_cli("serve", path, "--method", "ra-vla", "--port", "0")
    assert r.returncode == 2 and "stale" in r.stderr and "ra-vla.safetensors" in r.stderr
    # the next run clears the partial directory and trains on the new backbone; then it loads
    aw.run(store, aw.spec(pretrain_steps=3), stages=("fit-policy",))
    assert not partial.exists()
    assert np.isfinite(load_policy(store, "ra-vla").infer(aw.obs_of(store))["actions"]).all()


def test_fit_policy_keeps_unchanged_methods_across_runs_and_refits_when_the_backbone_changes(trained, tmp_path):
    store = aw.copy(trained, tmp_path / "toy")
    fp = store.stage_dir("fit-policy")
    sha = {m: checkpoint.file_sha256(fp / f"{m}.safetensors") for m in ("ra-vla", "raea")}
    r_sha = checkpoint.file_sha256(store.stage_dir("fit-retriever") / "default.safetensors")
    kept_r = aw.run(store, aw.spec(), stages=("fit-retriever",))["fit-retriever"]
    assert kept_r["default"]["reused"] is True  # carried into the new directory, byte for byte
    assert checkpoint.file_sha256(store.stage_dir("fit-retriever") / "default.safetensors") == r_sha
    again = aw.run(store, aw.spec(), stages=("fit-policy",))["fit-policy"]
    assert again["ra-vla"]["kept"] == "ra-vla" and again["raea"]["kept"] == "raea"
    assert checkpoint.load(fp / "ra-vla.safetensors")["state"]  # carried into the new directory
    aw.run(store, aw.spec(pretrain_steps=3), stages=("pretrain", "encode", "fit-retriever"))
    refit = aw.run(store, aw.spec(pretrain_steps=3), stages=("fit-policy",))["fit-policy"]
    assert "kept" not in refit["ra-vla"] and "kept" not in refit["raea"]
    assert checkpoint.file_sha256(fp / "ra-vla.safetensors") != sha["ra-vla"]
    load_policy(store, "raea")  # the refitted ones load: bound to the new backbone and tokens


def test_encode_refuses_a_tampered_episode_and_keeps_its_previous_outputs(trained, tmp_path):
    store = aw.copy(trained, tmp_path / "toy")
    before = json.loads((store.stage_dir("encode") / "manifest.json").read_text())
    i = store.episodes.select(split="context")[1]
    start = store.episodes.episode_start(i)
    action = zarr.open_array(tmp_path / "toy" / "episodes.zarr" / "data" / "action", mode="r+")
    action[start + 2, 0] = action[start + 2, 0] + 0.25  # one value, written behind the store's back
    with pytest.raises(
        RavlaError,
        match=rf"episode {i} \(visit-two\): its stored content does not match its hash; "
        r"stage 'encode' refuses it",
    ):
        aw.run(store, aw.spec(), stages=("encode",), force=True)
    assert json.loads((store.stage_dir("encode") / "manifest.json").read_text()) == before
    assert not (tmp_path / "toy" / ".encode.partial").exists()
    r = ravla_cli("buffer", "verify", tmp_path / "toy")
    assert r.returncode == 2 and f"episode {i}" in r.stderr


def test_a_buffer_rewritten_after_its_retriever_is_refused(trained, tmp_path):
    store = aw.copy(trained, tmp_path / "toy")
    data = store.read_buffer("context")
    data.keys = data.keys[::-1].copy()  # other keys, hashed and stored as a fresh buffer
    with store.writer():
        store.write_buffer("context", data)
    with pytest.raises(RavlaError, match="buffer 'context' is not the one fit-retriever keyed"):
        load_policy(store, "ra-vla")
    assert any("buffer 'context' is not the one it was made with" in p for p in store.verify())


def test_compose_reruns_a_stage_whose_input_stage_wrote_other_bytes_under_the_same_hash(trained, tmp_path):
    """A re-run that is not bit-for-bit (another backbone under the same pretrain hash, as a GPU run or
    another world size gives) makes encode run again: its manifest records its inputs' output digests."""
    from ravla.runner import _input_hash, _stage, _stage_hash, _up_to_date, read_manifest

    store = aw.copy(trained, tmp_path / "toy")
    sp, enc = aw.spec(), _stage("encode")
    emb = aw.tw.ToyEmbodiment()

    def encode_up_to_date() -> bool:
        return _up_to_date(
            read_manifest(store, "encode"), _stage_hash(sp, enc, _input_hash(sp, store, enc), emb), store, enc
        )

    assert encode_up_to_date()
    old = read_manifest(store, "pretrain")
    aw.run(store, aw.spec(pretrain_steps=3), stages=("pretrain",))
    m = read_manifest(store, "pretrain")
    assert m["outputs"] != old["outputs"]
    m["hash"] = old["hash"]  # the same stage hash, other weights
    (store.stage_dir("pretrain") / "manifest.json").write_text(json.dumps(m))
    assert _input_hash(sp, store, enc) == read_manifest(store, "encode")["inputs"]
    assert not encode_up_to_date()
