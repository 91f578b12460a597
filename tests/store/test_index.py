"""The episode index is verified: a corrupted ``meta/episode_ends`` is named and refused, never read as
crash leftovers (which would hide a committed episode and let the next append overwrite its frames)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from ravla.errors import RavlaError
from ravla.store.zarr_store import ZarrStore

N, T = 5, 12  # episodes of the test store, steps each: the last end is 60


def make_store(tmp_path: Path, episode_factory, n: int = N) -> Path:
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st")
    with st.writer():
        for i in range(n):
            st.episodes.append(episode_factory(T=T, seed=i, task=f"t{i % 2}"))
    return tmp_path / "st"


def reopen(path: Path) -> ZarrStore:
    return ZarrStore(ZarrStore.Options(root=str(path.parent)), path=path, create=False)


def tree_digest(path: Path) -> dict[str, str]:
    """sha256 of every file under ``path``: proof that nothing was written."""
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file() and p.name != ".writer.lock"
    }


def ravla(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ravla.cli", *args], capture_output=True, text=True, timeout=120)


def set_end(path: Path, i: int, value: int) -> None:
    ends = zarr.open_array(path / "episodes.zarr/meta/episode_ends", mode="r+")
    ends[i] = value


def test_last_end_past_the_data_is_named_by_verify_and_refused_by_readers_and_writers(tmp_path, episode_factory):
    from ravla.data.lerobot import write_lerobot
    from ravla.store.interchange import import_episodes

    path = make_store(tmp_path, episode_factory)
    set_end(path, N - 1, 83)  # the flip: the last end 556 -> 723, past the data (here 60 -> 83)
    before = tree_digest(path)

    r = ravla("buffer", "verify", str(path))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "meta/episode_ends" in r.stderr and "ok:" not in r.stdout
    for args in (("buffer", "info", str(path)), ("serve", str(path), "--method", "ra-vla", "--port", "0")):
        r = ravla(*args)  # serve refuses it before it loads anything (it reads no episode itself)
        assert r.returncode == 2 and "meta/episode_ends" in r.stderr and "Traceback" not in r.stderr, r.stderr

    st = reopen(path)
    assert any("meta/episode_ends" in p for p in st.verify())
    with pytest.raises(RavlaError, match="episode_ends"):
        len(st.episodes)
    with pytest.raises(RavlaError, match="episode_ends"):
        st.episodes.get(0)
    with st.writer(), pytest.raises(RavlaError, match="episode_ends"):
        st.episodes.append(episode_factory(T=T, seed=99))
    ds = tmp_path / "ds"
    write_lerobot([episode_factory(T=T, seed=50 + i) for i in range(2)], ds, fps=10)
    with pytest.raises(RavlaError, match="episode_ends"):
        import_episodes(ds, path, format="lerobot")
    assert tree_digest(path) == before  # nothing overwritten, nothing "repaired"

    set_end(path, N - 1, N * T)  # put the byte back: every episode is there again
    again = reopen(path)
    assert len(again.episodes) == N and again.verify() == []


def test_an_end_moved_inside_the_data_is_named(tmp_path, episode_factory):
    path = make_store(tmp_path, episode_factory)
    set_end(path, 2, 3 * T - 1)  # still rising and within the data: only the independent index sees it
    problems = reopen(path).verify()
    assert len(problems) == 1 and "does not match manifest.json's index" in problems[0]


def test_every_byte_flip_of_the_ends_chunk_is_named_or_changes_nothing(tmp_path, episode_factory):
    path = make_store(tmp_path, episode_factory)
    chunk = path / "episodes.zarr/meta/episode_ends/c/0"
    good = chunk.read_bytes()
    want = np.arange(1, N + 1) * T
    named = 0
    for pos in range(len(good)):
        for bit in (0x01, 0x80):
            flipped = bytearray(good)
            flipped[pos] ^= bit
            chunk.write_bytes(bytes(flipped))
            st = reopen(path)
            problems = st.verify()
            if problems:
                named += 1
                continue
            # not named: then what readers see is exactly what was committed
            assert len(st.episodes) == N and st.episodes.episode_ends.tolist() == want.tolist(), (pos, bit)
    chunk.write_bytes(good)
    assert named > 0 and reopen(path).verify() == []


def test_a_store_whose_index_covers_more_rows_than_the_data(tmp_path, episode_factory):
    path = make_store(tmp_path, episode_factory)
    action = zarr.open_array(path / "episodes.zarr/data/action", mode="r+")
    action.resize((N * T - 7, action.shape[1]))  # data/action lost its last rows; the index is intact
    st = reopen(path)
    problems = st.verify()
    assert len(problems) == 1
    assert f"data/action holds {N * T - 7} rows" in problems[0] and f"episode {N - 1} ends at {N * T}" in problems[0]
    with pytest.raises(RavlaError, match="covers more rows than the data"):
        len(st.episodes)
    before = tree_digest(path)
    with st.writer(), pytest.raises(RavlaError, match="covers more rows than the data"):
        st.episodes.append(episode_factory(T=T, seed=99))
    assert tree_digest(path) == before


def test_a_changed_count_in_the_manifest_is_named(tmp_path, episode_factory):
    path = make_store(tmp_path, episode_factory)
    m = json.loads((path / "manifest.json").read_text())
    assert m["episodes"]["count"] == N and m["episodes"]["frames"] == N * T
    for count in (N - 1, N + 1):  # one episode hidden, or one made up
        (path / "manifest.json").write_text(json.dumps({**m, "episodes": {**m["episodes"], "count": count}}))
        problems = reopen(path).verify()
        assert len(problems) == 1 and "index" in problems[0], problems


def test_a_corrupted_episode_info_entry_is_named(tmp_path, episode_factory):
    path = make_store(tmp_path, episode_factory)
    info = zarr.open_array(path / "episodes.zarr/meta/episode_info", mode="r+")
    info[3] = '{"task": "t1", "instruct'
    problems = reopen(path).verify()
    assert problems and "episode_info entry 3" in problems[0]


class Crash(BaseException):
    """The process dies here (in-process, so the test is quick: nothing after it runs)."""


def test_a_crash_at_any_write_of_an_append_commits_nothing_and_loses_nothing(tmp_path, episode_factory, monkeypatch):
    """Kill the append before each of its writes in turn: before the commit the store is as it was,
    from the commit on it holds the new episode whole; either way it verifies and the next append
    lands after the last committed episode. The commit is the last write."""
    import ravla.store.zarr_store as zs

    path = make_store(tmp_path, episode_factory, n=2)
    new = episode_factory(T=7, seed=42)
    writes: list[str] = []
    crash_at = [-1]

    def event(name: str) -> None:
        if len(writes) == crash_at[0]:
            raise Crash(name)
        writes.append(name)

    real_set, real_resize, real_write_json = zarr.Array.__setitem__, zarr.Array.resize, zs.write_json

    def setitem(self, key, value):
        event(f"set {self.path}")
        return real_set(self, key, value)

    def resize(self, *args, **kwargs):
        event(f"resize {self.path}")
        return real_resize(self, *args, **kwargs)

    def write_json(p, data):
        event(f"write {Path(p).name}")
        return real_write_json(p, data)

    monkeypatch.setattr(zarr.Array, "__setitem__", setitem)
    monkeypatch.setattr(zarr.Array, "resize", resize)
    monkeypatch.setattr(zs, "write_json", write_json)

    st = reopen(path)
    with st.writer():
        st.episodes.append(new)  # a clean run, to count its writes
    events = list(writes)
    assert events[-1] == "write manifest.json", events  # the commit is the last write
    assert [e for e in events if "data/" in e] and all(
        events.index(e) < events.index("write manifest.json") for e in events if "data/" in e
    )

    for k in range(len(events)):
        path_k = make_store(tmp_path / f"k{k}", episode_factory, n=2)
        writes.clear()
        crash_at[0] = k
        st = reopen(path_k)
        with pytest.raises(Crash), st.writer():
            st.episodes.append(new)
        crash_at[0] = -1
        after = reopen(path_k)  # what the next process sees
        assert len(after.episodes) == 2, (k, events[k])
        assert after.verify() == [], (k, events[k])
        with after.writer():
            assert after.episodes.append(episode_factory(T=5, seed=7)) == 2
        assert after.episodes.episode_ends.tolist() == [T, 2 * T, 2 * T + 5]
        assert reopen(path_k).verify() == []


def test_a_transaction_of_several_episodes_is_all_or_nothing(tmp_path, episode_factory):
    path = make_store(tmp_path, episode_factory, n=2)
    st = reopen(path)
    bad = episode_factory(T=T, seed=9)
    bad.data["state"] = bad.data["state"][:, :3]  # a state of another dimension, third in the batch
    with st.writer(), pytest.raises(RavlaError, match="'state' is float32"):
        st.episodes.extend([episode_factory(T=T, seed=7), episode_factory(T=T, seed=8), bad])
    after = reopen(path)
    assert len(after.episodes) == 2 and after.verify() == []
    with after.writer():
        assert after.episodes.extend([episode_factory(T=T, seed=7), episode_factory(T=T, seed=8)]) == [2, 3]
    assert reopen(path).verify() == [] and len(reopen(path).episodes) == 4


def test_a_store_without_the_manifest_index_still_refuses_an_end_past_the_data(tmp_path, episode_factory):
    """Stores written before the index existed commit by episode_ends alone: the rows check still holds."""
    path = make_store(tmp_path, episode_factory)
    m = json.loads((path / "manifest.json").read_text())
    del m["episodes"]
    (path / "manifest.json").write_text(json.dumps(m))
    assert len(reopen(path).episodes) == N
    set_end(path, N - 1, N * T + 9)
    problems = reopen(path).verify()
    assert len(problems) == 1 and "covers more rows than the data" in problems[0]
