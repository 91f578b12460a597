"""``ravla export``: a self-contained, hashed policy bundle that load_policy and ravla serve load, giving the
store's actions; bad destinations and a push to the hub while offline are one-line errors."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
import artifact_world as aw  # noqa: E402
import hub_cache  # noqa: E402

from ravla import load_policy  # noqa: E402  (the public API: a bundle needs no method)
from ravla.errors import RavlaError  # noqa: E402
from ravla.policy import bundle  # noqa: E402
from ravla.store import open_store  # noqa: E402

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(300)
RAVLA = [sys.executable, "-m", "ravla.cli"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("bundle")
    store = aw.make_store(root)
    aw.run(store, aw.spec())
    return root / "toy"


def ravla_cli(*args, env=None):
    return subprocess.run(
        RAVLA + [str(a) for a in args], capture_output=True, text=True, timeout=240, env={**ENV, **(env or {})}
    )


def _wait_healthy(proc: subprocess.Popen, port: int, timeout: float = 120) -> None:
    """Until the `ravla serve` in ``proc`` answers /healthz with 200 (failing if it exits first)."""
    deadline = time.monotonic() + timeout
    while True:
        assert proc.poll() is None, proc.stderr.read()
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1) as resp:
                if resp.status == 200:
                    return
        except OSError:
            pass
        assert time.monotonic() < deadline, "server did not come up"
        time.sleep(0.2)


@pytest.mark.parametrize("method", ["ra-vla", "raea", "vanilla"])
def test_export_then_load_policy_of_the_bundle_gives_the_stores_actions(trained, tmp_path, method):
    r = ravla_cli("export", trained, "--method", method, "--out", tmp_path / "b")
    assert r.returncode == 0, r.stderr
    assert f"exported {method} to" in r.stdout
    d = tmp_path / "b"
    files = {p.name for p in d.iterdir()}
    assert set(bundle.REQUIRED) | {bundle.HASHES} <= files
    assert not any(p.suffix in (".pt", ".pkl", ".pickle") for p in d.iterdir())
    hashes = json.loads((d / bundle.HASHES).read_text())["sha256"]
    assert set(hashes) == files - {bundle.HASHES}
    store = open_store(trained)
    a, b = load_policy(store, method), load_policy(d)
    assert b.metadata()["method"] == method and b.metadata()["buffer_segments"] == a.metadata()["buffer_segments"]
    for t in (0, 3, 7):
        obs = aw.obs_of(store, t)
        x, y = a.infer(obs), b.infer(obs)
        assert np.array_equal(x["actions"], y["actions"])
        assert np.array_equal(x["segment_ids"], y["segment_ids"])
    card = (d / "README.md").read_text()
    assert f"# {method}" in card and "reach-left" in card and "visit-two" in card and "train episodes: 4" in card


def test_a_bundle_file_changed_after_export_is_refused_naming_it(trained, tmp_path):
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    load_policy(d)
    for name in ("head.safetensors", "buffer.safetensors", "normalization.json"):
        data = (d / name).read_bytes()
        aw.flip(d / name, -3)
        with pytest.raises(RavlaError, match=rf"{name}: hash mismatch"):
            load_policy(d)
        (d / name).write_bytes(data)
    load_policy(d)
    (d / "retriever.safetensors").unlink()
    with pytest.raises(RavlaError, match="retriever.safetensors: listed in the bundle's hashes but missing"):
        load_policy(d)


def test_a_bundle_checks_its_parts_against_each_other_even_with_fresh_hashes(trained, tmp_path):
    """Swap in another store's backbone and re-hash the bundle: the head names the backbone it was made from."""
    other = aw.copy(trained, tmp_path / "other")
    aw.run(other, aw.spec(pretrain_steps=3), stages=("pretrain",))
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    (d / "backbone.safetensors").write_bytes((other.stage_dir("pretrain") / "backbone.safetensors").read_bytes())
    hashes = json.loads((d / bundle.HASHES).read_text())
    hashes["sha256"]["backbone.safetensors"] = bundle.artifacts.file_sha256(d / "backbone.safetensors")
    (d / bundle.HASHES).write_text(json.dumps(hashes))
    with pytest.raises(RavlaError, match=r"head.safetensors: was made from another pretrain/backbone.safetensors"):
        load_policy(d)


def test_export_without_the_buffer_leaves_it_out(trained, tmp_path):
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b", include_buffer=False)
    info = json.loads((d / bundle.INFO).read_text())
    assert info["buffer"] is None and info["buffer_segments"] == 0
    data, _, _ = bundle.decode_buffer(d / bundle.BUFFER)
    assert len(data) == 0 and data.features.shape[1:] == open_store(trained).read_buffer("context").features.shape[1:]
    with pytest.raises(RavlaError, match="needs a context buffer, and its buffer is empty"):
        load_policy(d)
    assert load_policy(bundle.export_bundle(trained, "vanilla", tmp_path / "v", include_buffer=False)).k == 0


@pytest.mark.parametrize("case", ["file", "not empty", "unknown method"])
def test_export_refuses_bad_input_with_one_line_and_writes_nothing(trained, tmp_path, case):
    out, method = tmp_path / "b", "ra-vla"
    if case == "file":
        out.write_text("x")
    elif case == "not empty":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    else:
        method = "nope"
    before = sorted(p.name for p in tmp_path.iterdir())
    r = ravla_cli("export", trained, "--method", method, "--out", out)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    want = {"file": "is a file", "not empty": "not empty", "unknown method": "no trained method 'nope'"}[case]
    assert want in r.stderr and str(out if case != "unknown method" else "method") in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    if case == "not empty":
        assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_push_to_hub_offline_is_one_line_and_leaves_the_bundle_it_would_upload(trained, tmp_path):
    r = ravla_cli(
        "export",
        trained,
        "--method",
        "ra-vla",
        "--out",
        tmp_path / "b",
        "--push-to-hub",
        "me/ra-vla",
        env={"HF_HUB_OFFLINE": "1"},
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "HF_HUB_OFFLINE" in r.stderr and "--push-to-hub" in r.stderr
    # what upload_folder would send: the whole bundle, and it loads
    bundle.verify_bundle(tmp_path / "b")
    assert load_policy(tmp_path / "b").metadata()["method"] == "ra-vla"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ravla_serve_of_a_bundle_answers_a_chunk(trained, tmp_path):
    from ravla.serve.client import PolicyClient

    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    port = _free_port()
    proc = subprocess.Popen(
        RAVLA + ["serve", str(d), "--port", str(port)],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_healthy(proc, port)
        store = open_store(trained)
        with PolicyClient(f"ws://127.0.0.1:{port}") as client:
            assert client.metadata()["method"] == "ra-vla"
            out = client.infer(aw.obs_of(store))
        assert out["actions"].shape == (16, 3) and np.isfinite(out["actions"]).all()
        assert out["segment_tasks"] == ["visit-two"]
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _rehash(d: Path) -> None:
    """What a forger does after changing files: hashes.json recomputed for every listed file."""
    hashes = json.loads((d / bundle.HASHES).read_text())
    hashes["sha256"] = {n: bundle.artifacts.file_sha256(d / n) for n in hashes["sha256"]}
    (d / bundle.HASHES).write_text(json.dumps(hashes))


@pytest.mark.parametrize(
    "case, name, says",
    [
        ("extra model.pkl", "model.pkl", "a file not listed in hashes.json"),
        ("extra head.pt", "head.pt", "a file not listed in hashes.json"),
        ("extra directory", "extras", "a directory not listed in hashes.json"),
        ("unlisted symlink", "passwd", "is a symlink"),
        ("listed weight is a symlink out", "head.safetensors", "is a symlink"),
        ("hashes.json is a symlink", "hashes.json", "is a symlink"),
    ],
)
def test_a_bundle_is_exactly_its_listed_files_and_refuses_anything_else_by_name(trained, tmp_path, case, name, says):
    """Before, an extra model.pkl or head.pt was accepted, a weight symlinked out of the bundle was
    followed, and an unlisted symlink to /etc/passwd ignored."""
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    if case.startswith("extra") and "directory" not in case:
        (d / name).write_bytes(b"\x80\x04not a pickle anyone will run")
    elif case == "extra directory":
        (d / name).mkdir()
        (d / name / "notes.txt").write_text("x")
    elif case == "unlisted symlink":
        (d / name).symlink_to("/etc/passwd")
    else:  # a listed file replaced by a link to a copy outside the bundle: same bytes, same hash
        outside = tmp_path / "other"
        outside.mkdir()
        (outside / name).write_bytes((d / name).read_bytes())
        (d / name).unlink()
        (d / name).symlink_to(Path("..") / "other" / name)
        if name != bundle.HASHES:
            listed = json.loads((d / bundle.HASHES).read_text())["sha256"]
            assert bundle.artifacts.file_sha256(d / name) == listed[name]
    with pytest.raises(RavlaError, match=rf"{name}: {says}"):
        load_policy(d)


@pytest.mark.slow
def test_ravla_serve_refuses_a_bundle_with_an_unlisted_file_in_one_line_before_listening(trained, tmp_path):
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    (d / "model.pkl").write_bytes(b"\x80\x04not a pickle anyone will run")
    r = ravla_cli("serve", d, "--port", "0")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "model.pkl: a file not listed in hashes.json" in r.stderr


@pytest.mark.parametrize("entry", ["../other/head.safetensors", "/etc/passwd", "sub/x.json", ".."])
def test_a_hashes_entry_outside_the_bundle_is_named_as_an_invalid_path_not_as_missing(trained, tmp_path, entry):
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    hashes = json.loads((d / bundle.HASHES).read_text())
    hashes["sha256"][entry] = "0" * 64
    (d / bundle.HASHES).write_text(json.dumps(hashes))
    with pytest.raises(RavlaError, match=rf"hashes.json: invalid path {entry!r} in hashes.json") as info:
        load_policy(d)
    assert "missing" not in str(info.value)


def _edit_json(path: Path, **changes) -> None:
    data = json.loads(path.read_text())
    for key, value in changes.items():
        target = data
        *parents, last = key.split("__")
        for k in parents:
            target = target[k]
        target[last] = value
    path.write_text(json.dumps(data, indent=1))


@pytest.mark.parametrize(
    "case, file, says",
    [
        ("method", "ravla-bundle.json", '\'method\' is "raea", but head.safetensors was trained as "ra-vla"'),
        ("grounding", "ravla-bundle.json", "'grounding' is"),
        ("spec hash", "ravla-bundle.json", "'spec_hash' is"),
        ("buffer size", "ravla-bundle.json", "says buffer 'context' of 5 segments"),
        ("spec", "spec.yaml", "is not the spec head.safetensors was trained with"),
        ("normalisation min", "normalization.json", r"is not the normalisation statistics .* \(state.min differs\)"),
        ("normalisation mean", "normalization.json", r"is not the normalisation statistics .* \(action.mean differs\)"),
    ],
)
def test_re_hashed_parts_that_do_not_belong_together_are_refused_naming_the_file(trained, tmp_path, case, file, says):
    """Before, a re-hashed ravla-bundle.json naming another method served ra-vla's weights as 'raea', and a
    re-hashed normalization.json (other min/max, a mean within the 1e-5 tolerance) loaded silently."""
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    norm = json.loads((d / bundle.NORMALIZATION).read_text())
    if case == "method":
        _edit_json(d / file, method="raea")
    elif case == "grounding":
        _edit_json(d / file, grounding={"kind": "pairwise", "k": 2})
    elif case == "spec hash":
        _edit_json(d / file, spec_hash="0" * 64)
    elif case == "buffer size":
        _edit_json(d / file, buffer_segments=5)
    elif case == "spec":
        (d / file).write_text((d / file).read_text().replace("name: toy", "name: another"))
    elif case == "normalisation min":
        _edit_json(d / file, state__min=[v - 1.0 for v in norm["state"]["min"]])
    else:
        _edit_json(d / file, action__mean=[v * (1 + 1e-6) for v in norm["action"]["mean"]])
    _rehash(d)
    with pytest.raises(RavlaError, match=rf"{file}: {says}"):
        load_policy(d, "raea" if case == "method" else None)


def test_an_export_removes_what_a_killed_export_left_and_keeps_a_running_ones(trained, tmp_path):
    """A killed ``ravla export`` leaves ``.NAME.partial-PID``; the next export to that destination removes
    it when PID is no longer running (as a stage's next run removes its ``.<stage>.partial``)."""
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(done.stdout)  # a process that has exited
    stale, running = tmp_path / f".b.partial-{dead}", tmp_path / f".b.partial-{os.getppid()}"
    other = tmp_path / f".c.partial-{dead}"  # another destination's: not this export's to remove
    for d in (stale, running, other):
        d.mkdir()
        (d / "head.safetensors").write_bytes(b"half written")
    bundle.export_bundle(trained, "ra-vla", tmp_path / "b")  # what `ravla export` runs
    assert not stale.exists() and running.is_dir() and other.is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([".c.partial-" + str(dead), running.name, "b"])
    bundle.verify_bundle(tmp_path / "b")


# -- Hub ids: a bundle read back through huggingface_hub's cache (hub_cache.py lays one out, no network) --


def _hub_env(cache: Path) -> dict[str, str]:
    return {"HF_HUB_CACHE": str(cache), "HF_HUB_OFFLINE": "1", "HF_HOME": str(cache.parent / "hf-home")}


HUB_LOAD = """
import json, sys
import numpy as np
import ravla
obs = dict(np.load(sys.argv[1], allow_pickle=False))
obs = {"images": {k[6:]: v for k, v in obs.items() if k.startswith("image.")}, "state": obs["state"],
       "instruction": str(obs["instruction"])}
policy = ravla.load_policy("me/ra-vla")
np.save(sys.argv[2], policy.infer(obs)["actions"])
errors = []
for target in ("lerobot/some-policy", "stores/nowhere"):
    try:
        ravla.load_policy(target)
    except ravla.RavlaError as exc:
        errors.append(str(exc))
print(json.dumps({"method": policy.metadata()["method"], "errors": errors}))
"""


@pytest.mark.slow
def test_a_hub_id_loads_and_serves_the_bundle_from_the_hub_cache_offline(trained, tmp_path):
    """load_policy("me/ra-vla") and ravla serve me/ra-vla read the bundle export --push-to-hub uploaded,
    from huggingface_hub's cache layout (symlinks into blobs/, refs/main, the Hub's .gitattributes),
    with HF_HUB_OFFLINE=1; an id neither local nor cached is one line saying so. Before, the id was
    taken as a store path ("which method? load_policy(store, method)")."""
    from ravla.serve.client import PolicyClient

    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    snap = hub_cache.lay_out(tmp_path / "hub", "me/ra-vla", d)
    assert (snap / "head.safetensors").is_symlink() and (snap / ".gitattributes").exists()
    store = open_store(trained)
    obs = aw.obs_of(store)
    np.savez(
        tmp_path / "obs.npz",
        state=obs["state"],
        instruction=obs["instruction"],
        **{f"image.{c}": v for c, v in obs["images"].items()},
    )
    env = {**ENV, **_hub_env(tmp_path / "hub")}
    r = subprocess.run(
        [sys.executable, "-c", HUB_LOAD, str(tmp_path / "obs.npz"), str(tmp_path / "a.npy")],
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["method"] == "ra-vla"
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), load_policy(d).infer(obs)["actions"])
    missing, nowhere = got["errors"]
    assert missing.startswith(
        "lerobot/some-policy: neither a local path nor a downloadable Hugging Face Hub model id (a ravla bundle): "
        "offline (HF_HUB_OFFLINE is set) and not in the Hugging Face cache"
    )
    assert "which method" not in missing and "\n" not in missing
    assert "nowhere" in nowhere and "which method" not in nowhere
    # ravla serve of the id, and of a missing id: one line, exit 2, before listening
    r = ravla_cli("serve", "lerobot/some-policy", "--port", "0", env=_hub_env(tmp_path / "hub"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "offline (HF_HUB_OFFLINE is set) and not in the Hugging Face cache" in r.stderr
    port = _free_port()
    proc = subprocess.Popen(
        RAVLA + ["serve", "me/ra-vla", "--port", str(port)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        _wait_healthy(proc, port)
        with PolicyClient(f"ws://127.0.0.1:{port}") as client:
            assert client.metadata()["method"] == "ra-vla"
            out = client.infer(obs)
        np.testing.assert_array_equal(out["actions"], np.load(tmp_path / "a.npy"))
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.mark.parametrize(
    "case, says",
    [
        ("as laid out", None),
        ("a link out of blobs", "head.safetensors: is a symlink"),
        ("an extra file", "model.pkl: a file not listed in hashes.json"),
        ("a changed blob", "head.safetensors: hash mismatch"),
    ],
)
def test_a_hub_cache_snapshot_is_a_bundle_whose_links_go_only_into_its_blobs(trained, tmp_path, case, says):
    """The snapshot's files are symlinks into the repo's blobs/ (allowed there, and only there); the
    Hub's .gitattributes is allowed beside them; anything else is refused as in any bundle."""
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    snap = hub_cache.lay_out(tmp_path / "hub", "me/ra-vla", d)
    if case == "a link out of blobs":
        (tmp_path / "elsewhere").write_bytes((snap / "head.safetensors").read_bytes())  # same bytes, same hash
        (snap / "head.safetensors").unlink()
        (snap / "head.safetensors").symlink_to(tmp_path / "elsewhere")
    elif case == "an extra file":
        (snap / "model.pkl").write_bytes(b"\x80\x04")
    elif case == "a changed blob":
        aw.flip((snap / "head.safetensors").resolve(), -3)
    if says is None:
        assert load_policy(snap).metadata()["method"] == "ra-vla"
    else:
        with pytest.raises(RavlaError, match=says):
            load_policy(snap)


def test_hf_download_local_dir_leftovers_load_and_nothing_else_does(trained, tmp_path):
    """hf download --local-dir writes the files, the Hub's .gitattributes and .cache/huggingface/."""
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    (d / ".gitattributes").write_bytes(b"*.safetensors filter=lfs diff=lfs merge=lfs -text\n")
    (d / ".cache" / "huggingface" / "download").mkdir(parents=True)
    (d / ".cache" / "huggingface" / "download" / "head.safetensors.metadata").write_text("0123\netag\n1.0\n")
    assert load_policy(d).metadata()["method"] == "ra-vla"
    (d / ".cache" / "other").mkdir()
    with pytest.raises(RavlaError, match=r"\.cache: a directory not listed in hashes.json"):
        load_policy(d)


def test_the_model_card_has_the_hubs_yaml_metadata_header(trained, tmp_path):
    import yaml

    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b")
    card = (d / "README.md").read_text()
    assert card.startswith("---\n")
    header, body = card[4:].split("\n---\n", 1)
    meta = yaml.safe_load(header)
    assert meta["library_name"] == "ravla" and meta["pipeline_tag"] == "robotics" and meta["license"] == "apache-2.0"
    assert meta["tags"][:4] == ["robotics", "ravla", "retrieval-augmented", "ra-vla"] and "pairwise" in meta["tags"]
    assert "datasets" not in meta  # a store collected in simulation names no Hub dataset
    assert body.lstrip().startswith("# ra-vla — a ravla policy")


@pytest.mark.slow
def test_serve_of_a_store_without_method_lists_its_trained_methods(trained):
    r = ravla_cli("serve", trained, "--port", "0")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "serving from a store needs --method, one of its trained methods: ra-vla, raea, vanilla" in r.stderr
    with pytest.raises(RavlaError, match=r"which method\? load_policy\(store, method\); trained there: ra-vla, raea"):
        load_policy(trained)


def test_a_bundle_carries_its_observation_map_and_refuses_one_for_other_cameras(trained, tmp_path):
    from ravla.serve.obs_map import parse

    m = parse("image.front=observation/image,image.wrist=observation/wrist_image,state=observation/state")
    d = bundle.export_bundle(trained, "ra-vla", tmp_path / "b", serve={"obs_map": m.model_dump()})
    assert load_policy(d).metadata()["method"] == "ra-vla"  # hashed with the rest
    assert parse(bundle.serving_config(d)["obs_map"]) == m  # what ravla serve then uses
    assert bundle.serving_config(bundle.export_bundle(trained, "ra-vla", tmp_path / "plain")) == {}
    with pytest.raises(RavlaError, match="--obs-map: observation map names cameras agentview, wrist; 'ra-vla' sees"):
        bundle.export_bundle(trained, "ra-vla", tmp_path / "c", serve={"obs_map": parse("openpi-libero").model_dump()})
    assert not (tmp_path / "c").exists()
