"""Imports are all-or-nothing and idempotent: the whole dataset is validated before the first write, a
kill leaves no partial import, and a re-run skips what the store already holds."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ravla.data.lerobot import EPISODES_PATH, write_lerobot
from ravla.errors import RavlaError
from ravla.store.interchange import import_episodes
from ravla.store.zarr_store import ZarrStore


def open_store(path: Path) -> ZarrStore:
    return ZarrStore(ZarrStore.Options(root=str(path.parent)), path=path, create=False)


def tree_digest(path: Path) -> dict[str, str]:
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file() and p.name != ".writer.lock"
    }


def dataset(tmp_path: Path, episode_factory, n: int = 3, T: int = 8, name: str = "ds") -> Path:
    write_lerobot(
        [episode_factory(T=T, seed=i, task=["lift", "stack"][i % 2]) for i in range(n)], tmp_path / name, fps=10
    )
    return tmp_path / name


def data_file(ds: Path) -> Path:
    return next((ds / "data").glob("chunk-*/file-*.parquet"))


def existing_store(tmp_path: Path, episode_factory, image: int = 16) -> Path:
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st")
    with st.writer():
        st.episodes.append(episode_factory(T=5, seed=77, image=image))
    return tmp_path / "st"


def refused(ds: Path, store: Path, match: str) -> None:
    """The import fails naming the problem, and the store is byte for byte as it was (or never made)."""
    before = tree_digest(store) if store.exists() else None
    with pytest.raises(RavlaError, match=match):
        import_episodes(ds, store, format="lerobot")
    if before is None:
        assert not store.exists(), "a refused import created a store"
    else:
        assert tree_digest(store) == before


def test_state_dimension_changing_between_episodes_imports_nothing(tmp_path, episode_factory):
    ds = dataset(tmp_path, episode_factory)
    t = pq.read_table(data_file(ds))
    ep = t.column("episode_index").to_pylist()
    states = [s + [0.5] if e == 2 else s for s, e in zip(t.column("observation.state").to_pylist(), ep, strict=True)]
    i = t.schema.get_field_index("observation.state")
    pq.write_table(t.set_column(i, "observation.state", pa.array(states, pa.list_(pa.float32()))), data_file(ds))
    refused(ds, tmp_path / "new", r"episode 2\): 'state' is \(7,\) per step, meta/info.json says \(6,\)")
    refused(ds, existing_store(tmp_path, episode_factory), "'state' is")


def test_an_episode_of_other_shapes_than_the_store_imports_nothing(tmp_path, episode_factory):
    ds = tmp_path / "ds"
    write_lerobot([episode_factory(T=8, seed=i, image=24) for i in range(2)], ds, fps=10)  # the store has 16x16 images
    refused(ds, existing_store(tmp_path, episode_factory), "the store's are")


def test_info_json_shapes_that_disagree_with_the_data_are_refused(tmp_path, episode_factory):
    ds = dataset(tmp_path, episode_factory)
    info = json.loads((ds / "meta/info.json").read_text())
    info["features"]["observation.images.wrist"]["shape"] = [32, 32, 3]
    (ds / "meta/info.json").write_text(json.dumps(info))
    refused(ds, tmp_path / "new", r"'image.wrist' is \(16, 16, 3\) per step, meta/info.json says \(32, 32, 3\)")


def _rewrite_episodes(ds: Path, fn) -> None:
    rows = pq.read_table(ds / EPISODES_PATH).to_pylist()
    pq.write_table(pa.Table.from_pylist(fn(rows)), ds / EPISODES_PATH)


def test_an_episode_index_gap_is_refused(tmp_path, episode_factory):
    ds = dataset(tmp_path, episode_factory)
    _rewrite_episodes(ds, lambda rows: [r for r in rows if r["episode_index"] != 1])
    t = pq.read_table(data_file(ds))
    keep = np.flatnonzero(np.asarray(t.column("episode_index").to_numpy()) != 1)
    pq.write_table(t.take(pa.array(keep)), data_file(ds))
    refused(ds, tmp_path / "new", "gap: episode 1 is missing")


def test_a_duplicated_episode_row_is_refused(tmp_path, episode_factory):
    ds = dataset(tmp_path, episode_factory)
    _rewrite_episodes(ds, lambda rows: rows + [dict(rows[0])])
    refused(ds, tmp_path / "new", "episode 0 appears twice")


def test_frames_of_an_episode_the_table_does_not_list_are_refused(tmp_path, episode_factory):
    ds = dataset(tmp_path, episode_factory)
    _rewrite_episodes(ds, lambda rows: rows[:2])
    refused(ds, tmp_path / "new", "frames of episode 2, which the episodes table does not list")


def test_truncated_parquet_and_corrupt_png_are_one_line_errors(tmp_path, episode_factory):
    ds = dataset(tmp_path, episode_factory)
    good = data_file(ds).read_bytes()
    data_file(ds).write_bytes(good[: len(good) // 2])
    refused(ds, tmp_path / "new", "unreadable parquet file")
    data_file(ds).write_bytes(good)
    t = pq.read_table(data_file(ds))
    imgs = t.column("observation.images.agentview").to_pylist()
    imgs[11] = {"bytes": imgs[11]["bytes"][:40], "path": None}  # episode 1, frame 3
    i = t.schema.get_field_index("observation.images.agentview")
    pq.write_table(t.set_column(i, t.schema.field(i), pa.array(imgs, t.schema.field(i).type)), data_file(ds))
    refused(ds, tmp_path / "new", r"episode 1\), camera agentview, frame 3: corrupt image")


def test_a_rerun_imports_nothing_twice(tmp_path, episode_factory):
    ds = dataset(tmp_path, episode_factory, n=3)
    first = import_episodes(ds, tmp_path / "st", format="lerobot")
    assert (first.imported, first.skipped) == (3, 0)
    again = import_episodes(ds, tmp_path / "st", format="lerobot")
    assert (again.imported, again.skipped) == (0, 3)
    bigger = dataset(tmp_path, episode_factory, n=5, name="ds5")  # the same 3 episodes and 2 more
    more = import_episodes(bigger, tmp_path / "st", format="lerobot")
    assert (more.imported, more.skipped) == (2, 3)
    st = open_store(tmp_path / "st")
    assert len(st.episodes) == 5 and len(st.episodes.hashes()) == 5 and st.verify() == []


def _hdf5(path: Path, n: int, state_dim: int = 6, T: int = 6) -> Path:
    rng = np.random.default_rng(sum(path.name.encode()) + n)
    with h5py.File(path, "w") as f:
        for d in range(n):
            g = f.create_group(f"data/demo_{d}")
            g["actions"] = rng.normal(size=(T, 7)).astype(np.float32)
            g["obs/ee_states"] = rng.normal(size=(T, state_dim)).astype(np.float32)
            g["obs/gripper_states"] = rng.normal(size=(T, 2)).astype(np.float32)
            g["obs/agentview_rgb"] = rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8)
            g["obs/eye_in_hand_rgb"] = rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8)
    return path


def test_hdf5_files_of_different_state_dims_import_nothing_then_rerun_skips(tmp_path):
    src = tmp_path / "demos"
    src.mkdir()
    _hdf5(src / "a_demo.hdf5", 2)
    _hdf5(src / "b_demo.hdf5", 2, state_dim=5)  # the second file's state is 7-d, the first's 8-d
    with pytest.raises(RavlaError, match="episode 2 has arrays"):
        import_episodes(src, tmp_path / "st", format="libero-hdf5")
    assert not (tmp_path / "st").exists()
    (src / "b_demo.hdf5").unlink()
    _hdf5(src / "b_demo.hdf5", 2)
    assert import_episodes(src, tmp_path / "st", format="libero-hdf5").imported == 4
    r = import_episodes(src, tmp_path / "st", format="libero-hdf5")
    assert (r.imported, r.skipped) == (0, 4) and len(open_store(tmp_path / "st").episodes) == 4


@pytest.mark.timeout(300)
def test_sigkill_of_a_real_import_leaves_no_partial_import_and_a_rerun_completes_it(tmp_path, episode_factory):
    """`ravla buffer import` killed while it writes: the store holds what it held before (the import is
    one transaction); the re-run imports every episode once, and a third run adds nothing."""
    n = 12
    ds = tmp_path / "ds"
    write_lerobot([episode_factory(T=30, seed=i, image=32) for i in range(n)], ds, fps=10)
    store = existing_store(tmp_path, episode_factory, image=32)
    cmd = [sys.executable, "-m", "ravla.cli", "buffer", "import", str(ds), "--store", str(store), "--format", "lerobot"]
    wrote = store / "episodes.zarr/data/image.wrist/c"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    before = len(list(wrote.rglob("*")))  # the one episode already stored
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list(wrote.rglob("*"))) > before + 20:  # frames of the new episodes are being written
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the import finished before it could be killed: make the dataset larger"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    st = open_store(store)
    assert len(st.episodes) == 1 and st.verify() == []  # nothing of the killed import is visible
    assert len(list(wrote.rglob("*"))) > before  # and the kill did land inside its writes

    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    assert f"imported {n} episodes" in " ".join(r.stdout.split())
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    said = " ".join(r.stdout.split())  # the console wraps long lines
    assert r.returncode == 0 and "imported 0 episodes" in said and f"{n} already there" in said
    st = open_store(store)
    assert len(st.episodes) == n + 1 and len(st.episodes.hashes()) == n + 1 and st.verify() == []


def test_a_corrupt_chunk_in_an_hdf5_demo_is_named_and_imports_nothing(tmp_path):
    src = tmp_path / "demos"
    src.mkdir()
    path = _hdf5(src / "a_demo.hdf5", 3)
    with h5py.File(path, "a") as f:  # demo_1's actions, compressed, so that a flipped chunk fails to decode
        g = f["data/demo_1"]
        a = g["actions"][:]
        del g["actions"]
        g.create_dataset("actions", data=a, chunks=a.shape, compression="gzip")
        info = g["actions"].id.get_chunk_info(0)
    raw = bytearray(path.read_bytes())
    for i in range(info.byte_offset + 4, info.byte_offset + info.size - 4):
        raw[i] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(RavlaError, match=r"a_demo.hdf5:data/demo_1: unreadable demo"):
        import_episodes(src, tmp_path / "st", format="libero-hdf5")
    assert not (tmp_path / "st").exists()
