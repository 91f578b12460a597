"""LeRobot v3 (image mode) export and import, in the real on-disk format."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ravla.data.lerobot import read_lerobot, write_lerobot
from ravla.errors import RavlaError
from ravla.store.interchange import export_episodes, import_episodes
from ravla.store.zarr_store import ZarrStore


def test_round_trip_is_lossless(tmp_path, episode_factory):
    eps = [episode_factory(T=10 + i, seed=i, task=["lift", "stack"][i % 2]) for i in range(3)]
    write_lerobot(eps, tmp_path / "ds", fps=10)
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3 and info["total_frames"] == 33
    assert info["features"]["observation.images.agentview"]["dtype"] == "image"
    tasks = pq.read_table(tmp_path / "ds/meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    back = list(read_lerobot(tmp_path / "ds"))
    assert [b.meta.task for b in back] == ["lift", "stack", "lift"]
    for a, b in zip(eps, back, strict=True):
        for k in a.data:
            np.testing.assert_array_equal(a.data[k], b.data[k])  # PNG is lossless
        assert b.meta.instruction == a.meta.instruction and b.meta.seed == a.meta.seed


def test_store_export_then_import(tmp_path, episode_factory):
    src = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="src")
    with src.writer():
        for i in range(2):
            src.episodes.append(episode_factory(T=9, seed=i))
    assert export_episodes(tmp_path / "src", tmp_path / "ds", fps=10) == 2
    assert import_episodes(tmp_path / "ds", tmp_path / "dst", format="lerobot").imported == 2
    dst = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="dst")
    assert [m.sha256 for m in dst.episodes.metas()] == [m.sha256 for m in src.episodes.metas()]


def _rewrite_data(root, fn):
    path = next((root / "data").glob("chunk-*/file-*.parquet"))
    pq.write_table(fn(pq.read_table(path)), path)


def test_missing_column_is_named(tmp_path, episode_factory):
    write_lerobot([episode_factory(T=8)], tmp_path / "ds", fps=10)
    _rewrite_data(tmp_path / "ds", lambda t: t.drop_columns(["action"]))
    with pytest.raises(RavlaError, match="data table has no column 'action'"):
        list(read_lerobot(tmp_path / "ds"))


def test_mismatched_lengths_are_refused_and_the_store_is_untouched(tmp_path, episode_factory):
    write_lerobot([episode_factory(T=8, seed=0), episode_factory(T=8, seed=1)], tmp_path / "ds", fps=10)
    _rewrite_data(tmp_path / "ds", lambda t: t.slice(0, 13))  # the second episode loses 3 frames
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="dst")
    with st.writer():
        st.episodes.append(episode_factory(T=5, seed=9))
    with pytest.raises(RavlaError, match=r"episode 1\): episodes table says 8 frames, data has 5"):
        import_episodes(tmp_path / "ds", tmp_path / "dst", format="lerobot")
    again = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="dst")
    assert len(again.episodes) == 1 and again.verify() == []  # nothing added, nothing lost


def test_nan_state_is_refused(tmp_path, episode_factory):
    write_lerobot([episode_factory(T=8)], tmp_path / "ds", fps=10)

    def poison(t):
        states = t.column("observation.state").to_pylist()
        states[3][1] = float("nan")
        i = t.schema.get_field_index("observation.state")
        return t.set_column(i, t.schema.field(i), pa.array(states, type=t.schema.field(i).type))

    _rewrite_data(tmp_path / "ds", poison)
    with pytest.raises(RavlaError, match="'state' has NaN/inf at step 3"):
        list(read_lerobot(tmp_path / "ds"))
