"""Stores on object storage, against a real S3 API: moto's server on 127.0.0.1, started and stopped here.

Nothing talks to anything but that server: the endpoint is set in the environment and in the
stores' storage options, the credentials are dummies, and EC2 metadata lookups are off.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")

from ravla.errors import RavlaError  # noqa: E402
from ravla.store.base import BufferData  # noqa: E402
from ravla.store.zarr_store import ZarrStore  # noqa: E402

PROCS = str(Path(__file__).with_name("procs.py"))
sys.path.insert(0, str(Path(PROCS).parent))
import procs  # noqa: E402
import writers  # noqa: E402
from writers import wait_line  # noqa: E402

sys.path.pop(0)

_buckets = itertools.count()


@pytest.fixture(scope="module")
def endpoint():
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    url = f"http://{host}:{port}"
    with pytest.MonkeyPatch.context() as mp:
        for k, v in {
            "AWS_ENDPOINT_URL": url,
            "AWS_ACCESS_KEY_ID": "testing",
            "AWS_SECRET_ACCESS_KEY": "testing",
            "AWS_DEFAULT_REGION": "us-east-1",
            "AWS_EC2_METADATA_DISABLED": "true",
        }.items():
            mp.setenv(k, v)
        mp.delenv("AWS_PROFILE", raising=False)
        yield url
    server.stop()


@pytest.fixture
def bucket(endpoint, tmp_path, monkeypatch):
    """A fresh bucket's URL; stage outputs staged under tmp_path."""
    import boto3

    name = f"ravla-test-{next(_buckets)}"
    boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket=name)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return f"s3://{name}"


def s3_store(root: str, name: str = "st", **options) -> ZarrStore:
    return ZarrStore(
        ZarrStore.Options(root=root, storage_options={"endpoint_url": os.environ["AWS_ENDPOINT_URL"]}, **options),
        name=name,
    )


def s3fs_(endpoint):
    import s3fs

    return s3fs.S3FileSystem(endpoint_url=endpoint, skip_instance_cache=True, use_listings_cache=False)


def ravla(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ravla.cli", *args], capture_output=True, text=True, timeout=timeout)


def spawn(*args: object, lease: float = 60) -> subprocess.Popen:
    return writers.spawn(*args, lease=lease)


def small_buffer(n: int = 5) -> BufferData:
    rng = np.random.default_rng(3)
    return BufferData(
        keys=rng.normal(size=(n, 8)).astype(np.float32),
        features=rng.normal(size=(n, 4, 6)).astype(np.float32),
        states=rng.normal(size=(n, 3)).astype(np.float32),
        chunks=rng.normal(size=(n, 5, 7)).astype(np.float32),
        mask=np.ones((n, 5), bool),
        episode=np.arange(n, dtype=np.int64),
        t=np.arange(n, dtype=np.int64) * 4,
        task=np.array([f"t{i % 2}" for i in range(n)], dtype=object),
        attrs={"normalization": {"mean": [0.5]}, "segments": {"horizon": 5}},
    )


def test_append_read_verify_on_s3_equal_the_local_store(tmp_path, bucket, episode_factory):
    eps = [episode_factory(T=20 + i, seed=i, task=f"t{i % 2}") for i in range(4)]
    local = ZarrStore(ZarrStore.Options(root=str(tmp_path / "local")), name="st")
    remote = s3_store(bucket)
    for st in (local, remote):
        with st.writer():
            assert st.episodes.extend(eps[:2]) == [0, 1]
            assert st.episodes.append(eps[2]) == 2
            assert st.episodes.append(eps[3]) == 3
            st.write_buffer("context", small_buffer())
            st.update_manifest(normalization={"state": [1.0, 2.0]})
    a = ZarrStore(ZarrStore.Options(root=str(tmp_path / "local")), name="st", create=False)
    b = pickle.loads(pickle.dumps(s3_store(bucket)))  # as an evaluation worker gets it: reopened by URL
    assert b.path is None and b.url == f"{bucket}/st"
    assert a.episodes.episode_ends.tolist() == b.episodes.episode_ends.tolist() == [20, 41, 63, 86]
    assert a.manifest()["episodes"] == b.manifest()["episodes"]
    assert a.manifest()["normalization"] == b.manifest()["normalization"]
    assert a.episodes.keys() == b.episodes.keys()
    frames = np.array([85, 0, 3, 3, 40, 62])
    for key in a.episodes.keys():
        np.testing.assert_array_equal(a.episodes.read(key, frames), b.episodes.read(key, frames))
    for i in range(4):
        assert a.episodes.meta(i) == b.episodes.meta(i)
        for key, value in b.episodes.get(i).data.items():
            np.testing.assert_array_equal(value, eps[i].data[key])
    ba, bb = a.read_buffer("context"), b.read_buffer("context")
    for f in BufferData.ARRAYS:
        np.testing.assert_array_equal(getattr(ba, f), getattr(bb, f))
    assert ba.attrs == bb.attrs and a.buffers() == b.buffers() == ["context"]
    assert a.verify() == [] and b.verify() == []
    from ravla.serve.cli import _store_of

    assert _store_of(f"{bucket}/st")[1].url == f"{bucket}/st"  # `ravla serve s3://…` opens it by URL
    r = ravla("buffer", "verify", f"{bucket}/st")
    assert r.returncode == 0, r.stderr
    assert "ok: 4 episodes and 5 segments in 1 buffer(s) match their hashes" in r.stdout


def test_a_second_writer_is_refused_with_a_clear_message_then_waits(bucket):
    url = f"{bucket}/locked"
    first = spawn("write", url, 0, 3, 20, 16, 3.0, "nowait")
    wait_line(first, "locked")
    second = subprocess.run(
        [sys.executable, PROCS, "write", url, "10", "1", "20", "16", "0", "nowait"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert second.returncode != 0
    assert f"{url}: another process (" in second.stderr and f"pid {first.pid}, lease .writer.lease)" in second.stderr
    assert "is writing to this store; one writer at a time (wait for it, or pass wait=True / --wait)" in second.stderr
    waiter = spawn("write", url, 10, 2, 20, 16, 0, "wait")
    assert first.wait(120) == 0 and waiter.wait(120) == 0, waiter.stderr.read()
    st = s3_store(bucket, "locked")
    assert len(st.episodes) == 5 and st.verify() == []
    assert [m.seed for m in st.episodes.metas()] == [0, 1, 2, 10, 11]
    # both gave their lease back: a third writer takes it at once
    with st.writer():
        pass


def test_a_crashed_writers_lease_is_taken_over_once_it_lapses(bucket):
    url = f"{bucket}/lapsed"
    holder = spawn("write", url, 0, 1, 10, 8, 600, "nowait", lease=3)
    wait_line(holder, "locked")
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait(10)
    st = s3_store(bucket, "lapsed", lease_seconds=3)
    with pytest.raises(RavlaError, match=r"another process .* is writing to this store.*taken over 3 s after"):
        with st.writer():
            pass
    t0 = time.monotonic()
    with st.writer(wait=True, timeout=60):
        st.episodes.append(procs.episode(5, 10, 8))
    assert time.monotonic() - t0 < 30
    assert len(s3_store(bucket, "lapsed").episodes) == 1


def test_a_lease_renewed_in_the_background_outlives_its_length(bucket):
    st = s3_store(bucket, "renewed", lease_seconds=1.5)
    with st.writer():
        time.sleep(4)  # past two lease lengths: only renewal keeps it
        other = s3_store(bucket, "renewed", lease_seconds=1.5)
        with pytest.raises(RavlaError, match="another process"):
            with other.writer():
                pass
        st.episodes.append(procs.episode(1, 10, 8))  # its commit checks the lease is still its own
    assert len(s3_store(bucket, "renewed").episodes) == 1


def test_a_writer_that_lost_its_lease_commits_nothing(bucket, endpoint):
    st = s3_store(bucket, "stolen")
    with st.writer():
        st.episodes.append(procs.episode(0, 10, 8))
    fs = s3fs_(endpoint)
    lease = f"{bucket[5:]}/stolen/.writer.lease"
    with pytest.raises(RavlaError, match="lost the writer lease"):
        with st.writer():
            fs.pipe_file(lease, json.dumps({"owner": "elsewhere", "token": "x", "expires": time.time() + 60}).encode())
            st.episodes.append(procs.episode(1, 10, 8))
    fs.rm_file(lease)
    again = s3_store(bucket, "stolen")
    assert len(again.episodes) == 1 and again.verify() == []


@pytest.mark.slow
def test_sigkill_mid_append_on_s3_leaves_the_committed_episodes_intact(bucket):
    import zarr

    url = f"{bucket}/crash"
    mid_append_kills = 0
    for attempt, fraction in enumerate((0.5, 0.75, 0.9, 0.3)):  # of the append time just measured
        start = 100 * attempt
        proc = spawn("write", url, start, 30, 40, 16, 0, "wait", lease=2)
        writers.kill_mid_append(proc, start, fraction)
        st = s3_store(bucket, "crash", lease_seconds=2)
        n = len(st.episodes)
        assert st.verify() == []  # every committed episode whole; nothing half-written visible
        rows = zarr.open_group(f"{url}/episodes.zarr", mode="r")["data/action"].shape[0]
        mid_append_kills += rows > int(st.episodes.episode_ends[-1])
        with st.writer(wait=True, timeout=60):  # the dead writer's lease lapses after 2 s
            i = st.episodes.append(procs.episode(999, 30, 16))
        assert i == n and int(st.episodes.episode_ends[-1] - st.episodes.episode_ends[-2]) == 30
        assert st.verify() == []
    assert mid_append_kills >= 1, "no kill landed inside an append; the test proved nothing"


class Crash(Exception):
    pass


@pytest.mark.slow
def test_a_crash_at_any_write_of_an_s3_append_commits_nothing_and_loses_nothing(bucket, episode_factory, monkeypatch):
    """The local test's proof, on S3: the append killed before each of its writes in turn."""
    import zarr

    import ravla.store.zarr_store as zs

    def make(name: str) -> ZarrStore:
        st = s3_store(bucket, name)
        with st.writer():
            st.episodes.extend([episode_factory(T=6, seed=i, cams=("agentview",)) for i in range(2)])
        return s3_store(bucket, name)

    new = episode_factory(T=7, seed=42, cams=("agentview",))
    writes: list[str] = []
    crash_at = [-1]

    def event(name: str) -> None:
        if len(writes) == crash_at[0]:
            raise Crash(name)
        writes.append(name)

    real_set, real_resize, real_write_json = zarr.Array.__setitem__, zarr.Array.resize, zs.write_json
    monkeypatch.setattr(
        zarr.Array, "__setitem__", lambda self, k, v: (event(f"set {self.path}"), real_set(self, k, v))[1]
    )
    monkeypatch.setattr(
        zarr.Array, "resize", lambda self, *a, **kw: (event(f"resize {self.path}"), real_resize(self, *a, **kw))[1]
    )
    monkeypatch.setattr(zs, "write_json", lambda p, data: (event(f"write {p.name}"), real_write_json(p, data))[1])

    st = make("clean")
    writes.clear()
    with st.writer():
        st.episodes.append(new)
    events = list(writes)
    assert events[-1] == "write manifest.json", events
    for k in range(len(events)):
        st = make(f"k{k}")
        writes.clear()
        crash_at[0] = k
        with pytest.raises(Crash), st.writer():
            st.episodes.append(new)
        crash_at[0] = -1
        after = s3_store(bucket, f"k{k}")
        assert len(after.episodes) == 2 and after.verify() == [], (k, events[k])
        with after.writer():  # the crashed writer gave its lease back on the way out
            assert after.episodes.append(episode_factory(T=5, seed=7, cams=("agentview",))) == 2
        assert after.episodes.episode_ends.tolist() == [6, 12, 17]
        assert s3_store(bucket, f"k{k}").verify() == []


def test_verify_names_a_flipped_byte_in_an_s3_object(bucket, endpoint, episode_factory):
    st = s3_store(bucket, "flip", lowdim_chunk=24)  # one episode of 24 steps per chunk of state
    with st.writer():
        st.episodes.extend([episode_factory(T=24, seed=i, task=f"t{i}") for i in range(3)])
        st.write_buffer("context", small_buffer())
    fs = s3fs_(endpoint)
    root = f"{bucket[5:]}/flip"
    for key in (f"{root}/episodes.zarr/data/state/c/1/0", f"{root}/buffers/context.zarr/keys/c/0/0"):
        raw = bytearray(fs.cat_file(key))
        raw[len(raw) // 2] ^= 0x01
        fs.pipe_file(key, bytes(raw))
    problems = s3_store(bucket, "flip").verify()
    assert problems and any(p.startswith("episode 1") for p in problems), problems
    assert not any(p.startswith(("episode 0", "episode 2")) for p in problems), problems
    assert any("buffer 'context'" in p for p in problems), problems
    r = ravla("buffer", "verify", f"{bucket}/flip")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "episode 1" in r.stderr and "buffer 'context'" in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(f"error: {bucket}/flip: ")


def test_bad_url_missing_bucket_and_missing_extra_are_one_line_errors(bucket):
    cases = [
        (
            ("buffer", "verify", "s3://no-such-bucket/x/st"),
            "s3://no-such-bucket/x/st: bucket 'no-such-bucket' does not exist; create it first",
        ),
        (("buffer", "info", "nosuch://a/b"), "nosuch://a/b: not a store URL"),
        (("buffer", "verify", f"{bucket}/never-written"), f"{bucket}/never-written: no ravla store here"),
        (
            ("compose", "configs/quickstart.yaml", "-o", "store.root=s3://no-such-bucket/runs", "--until", "collect"),
            "bucket 'no-such-bucket' does not exist",
        ),
    ]
    repo = Path(__file__).resolve().parents[2]
    for args, want in cases:
        r = subprocess.run(
            [sys.executable, "-m", "ravla.cli", *args], capture_output=True, text=True, timeout=120, cwd=repo
        )
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and want in lines[0], (args, r.stderr)
    # s3fs not installed: the extra is named
    code = (
        "import sys; sys.modules['s3fs'] = None; from ravla.cli import main; main(['buffer', 'verify', 's3://b/x/st'])"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and lines == ["error: s3://b/x/st: a s3:// store needs s3fs: pip install 'ravla[s3]'"], (
        r.stderr
    )


def test_stage_outputs_go_up_manifest_last_and_a_crash_mid_put_leaves_the_stage_undone(
    bucket, endpoint, tmp_path, monkeypatch
):
    from ravla.runner import read_manifest

    st = s3_store(bucket, "stages", staging=str(tmp_path / "a"))
    fs = st.loc.fs
    order: list[str] = []
    real_put = fs.put_file  # fsspec sets its sync methods on the instance

    def put_file(lpath, rpath, *a, **kw):
        order.append(rpath.rsplit("/", 1)[-1])
        return real_put(lpath, rpath, *a, **kw)

    monkeypatch.setattr(fs, "put_file", put_file)
    with st.writer():
        d = st.stage_dir("pretrain")
        assert d == tmp_path / "a" / "pretrain"
        (d / "backbone.pt").write_bytes(b"weights" * 100)
        (d / "train").mkdir()
        (d / "train" / "features.npz").write_bytes(b"f" * 50)
        (d / "manifest.json").write_text(json.dumps({"stage": "pretrain", "hash": "h1"}))
        st.publish_stage("pretrain")
    assert order[-1] == "manifest.json" and sorted(order) == ["backbone.pt", "features.npz", "manifest.json"]

    # another machine (another staging directory) reads what was put
    other = s3_store(bucket, "stages", staging=str(tmp_path / "b"))
    assert read_manifest(other, "pretrain") == {"stage": "pretrain", "hash": "h1"}
    e = other.stage_dir("pretrain")
    assert (e / "backbone.pt").read_bytes() == b"weights" * 100 and (e / "train/features.npz").read_bytes() == b"f" * 50

    # a rerun changes one file and drops one: only those change up there
    order.clear()
    with st.writer():
        (d / "backbone.pt").write_bytes(b"new weights")
        (d / "train" / "features.npz").unlink()
        (d / "manifest.json").write_text(json.dumps({"stage": "pretrain", "hash": "h2"}))
        st.publish_stage("pretrain")
    assert order == ["backbone.pt", "manifest.json"]
    remote = sorted(p.rsplit("/", 1)[-1] for p in fs.find(f"{bucket[5:]}/stages/pretrain"))
    assert remote == ["backbone.pt", "manifest.json"]
    # the other machine, which looked before, sees the new run (its manifest changed up there)
    assert read_manifest(other, "pretrain") == {"stage": "pretrain", "hash": "h2"}
    assert (e / "backbone.pt").read_bytes() == b"new weights"

    # a crash after the first put: the stage has no manifest up there, so compose runs it again
    def failing_put(lpath, rpath, *a, **kw):
        if rpath.endswith("manifest.json"):
            raise OSError(5, "connection reset")
        return real_put(lpath, rpath, *a, **kw)

    monkeypatch.setattr(fs, "put_file", failing_put)
    with st.writer():
        (d / "backbone.pt").write_bytes(b"newer weights")
        (d / "manifest.json").write_text(json.dumps({"stage": "pretrain", "hash": "h3"}))
        with pytest.raises(RavlaError, match="its manifest was not written, so the stage runs again"):
            st.publish_stage("pretrain")
    fresh = s3_store(bucket, "stages", staging=str(tmp_path / "c"))
    assert read_manifest(fresh, "pretrain") is None


@pytest.mark.slow
def test_the_quickstart_cut_to_seconds_runs_on_s3_and_a_second_machine_finds_every_stage_done(
    bucket, endpoint, tmp_path
):
    """`ravla compose configs/quickstart.yaml -o store.root=s3://…` end to end (the full-size run is
    scripts/quickstart-s3.py), with two evaluation workers that reopen the store from its URL; then the
    same command from another staging directory (another machine) skips every stage."""
    repo = Path(__file__).resolve().parents[2]
    overrides = [
        f"store.root={bucket}/runs",
        "tasks.train=[open-drawer, press-button]",
        "source.demos_per_task=2",
        "context.demos_per_task=2",
        "pretrain.steps=2",
        "fit_retriever.steps=2",
        "fit_policy.steps=2",
        "evaluate.trials_per_task=2",
        "evaluate.workers=2",
        "evaluate.sctx_samples=8",
        "evaluate.latency_runs=1",
        "evaluate.latency_ks=[1, 2]",
        "evaluate.max_steps=24",
    ]
    args = [sys.executable, "-m", "ravla.cli", "compose", "configs/quickstart.yaml"]
    for o in overrides:
        args += ["-o", o]

    def compose(cache: str) -> subprocess.CompletedProcess:
        env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / cache)}
        return subprocess.run(args, capture_output=True, text=True, timeout=900, cwd=repo, env=env)

    r = compose("machine-a")
    assert r.returncode == 0, r.stderr[-3000:]
    assert any(line.startswith("│ ra-vla ") for line in r.stdout.splitlines())  # its row of the results table
    assert not (repo / "s3:").exists()  # nothing wrote a local directory named after the URL
    fs = s3fs_(endpoint)
    store = f"{bucket[5:]}/runs/quickstart"
    for stage in ("collect", "pretrain", "encode", "fit-retriever", "fit-policy", "evaluate", "report"):
        assert fs.exists(f"{store}/{stage}/manifest.json"), stage
    assert fs.exists(f"{store}/fit-policy/ra-vla.safetensors") and fs.exists(f"{store}/report/report.md")
    v = ravla("buffer", "verify", f"{bucket}/runs/quickstart")
    assert v.returncode == 0 and v.stdout.startswith("ok: "), v.stderr
    again = compose("machine-b")
    assert again.returncode == 0, again.stderr[-3000:]
    rows = [[c.strip() for c in line.split("│")[1:3]] for line in again.stdout.splitlines() if "│" in line]
    stages = ("collect", "pretrain", "encode", "fit-retriever", "fit-policy", "evaluate", "report")
    status = {stage: st for stage, st in rows if stage in stages}  # the stage table: stage │ status │ …
    assert status == dict.fromkeys(stages, "skipped"), again.stdout


def test_buffer_import_info_verify_and_export_honour_a_store_url(bucket, endpoint, tmp_path, episode_factory):
    """`--store s3://…` imports into the bucket (it made a local directory `./s3:/…` before), and the
    commands that read a store take the same URL; none of them leaves a local `s3:` directory."""
    from ravla.data.episode import episode_hash
    from ravla.data.lerobot import write_lerobot

    eps = [episode_factory(T=8 + i, seed=i) for i in range(3)]
    write_lerobot(eps, tmp_path / "ds", fps=10)
    url = f"{bucket}/runs/demos"

    def run(*args: str) -> subprocess.CompletedProcess:
        r = subprocess.run(
            [sys.executable, "-m", "ravla.cli", *args], capture_output=True, text=True, timeout=180, cwd=tmp_path
        )
        r.stdout = " ".join(r.stdout.split())  # the console wraps long lines
        return r

    r = run("buffer", "import", str(tmp_path / "ds"), "--store", url, "--format", "lerobot")
    assert r.returncode == 0 and f"imported 3 episodes from {tmp_path / 'ds'} into {url}" in r.stdout, r.stderr
    assert not (tmp_path / "s3:").exists()
    assert s3fs_(endpoint).exists(f"{url[len('s3://') :]}/manifest.json")
    st = s3_store(f"{bucket}/runs", "demos")
    assert st.episodes.hashes() == {episode_hash(e.data) for e in eps}
    r = run("buffer", "info", url)
    assert r.returncode == 0 and f"{url}: 3 episodes" in r.stdout, r.stdout + r.stderr
    r = run("buffer", "verify", url)
    assert r.returncode == 0 and "ok: 3 episodes" in r.stdout, r.stderr
    r = run("buffer", "export", url, str(tmp_path / "out"), "--format", "lerobot")
    assert r.returncode == 0 and (tmp_path / "out/meta/info.json").is_file(), r.stderr
    # an import again into the URL skips all three: it reads the same store
    r = run("buffer", "import", str(tmp_path / "ds"), "--store", url, "--format", "lerobot")
    assert r.returncode == 0 and "imported 0 episodes" in r.stdout and "3 already there" in r.stdout, r.stderr
    assert not (tmp_path / "s3:").exists()


def test_a_url_where_a_local_directory_is_needed_or_one_that_lost_its_slashes_is_one_line(bucket, tmp_path):
    cases = [
        (("buffer", "import", f"{bucket}/ds", "--store", "st", "--format", "lerobot"), "must be a local directory"),
        (("buffer", "export", "st", f"{bucket}/out"), "must be a local directory"),
        (("buffer", "info", "s3:/bucket/st"), "looks like a URL with its '//' lost"),
        (("buffer", "import", "ds", "--store", "s3:/bucket/st", "--format", "lerobot"), "its '//' lost"),
        (("export", "s3:/bucket/st", "-m", "ra-vla", "--out", "b"), "its '//' lost"),
        (("export", "st", "-m", "ra-vla", "--out", f"{bucket}/bundle"), "its '//' lost"),
    ]
    (tmp_path / "ds").mkdir()
    (tmp_path / "st").mkdir()
    ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st").update_manifest(note="x")
    for args, want in cases:
        r = subprocess.run(
            [sys.executable, "-m", "ravla.cli", *args], capture_output=True, text=True, timeout=120, cwd=tmp_path
        )
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and want in lines[0], (args, r.stderr)
        assert not (tmp_path / "s3:").exists(), args
