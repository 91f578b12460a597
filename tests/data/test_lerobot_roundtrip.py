"""store → LeRobot v3 → store, both modes: episodes, splits, task text, fps, robot type and feature
names come back; image mode exactly, video mode within its codec's tolerance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ravla.data.lerobot import EPISODES_PATH, VideoOptions
from ravla.data.lerobot_video import available_encoders
from ravla.errors import RavlaError
from ravla.store.interchange import export_episodes, import_episodes
from ravla.store.zarr_store import ZarrStore

RECORD = {
    "robot_type": "ur5e",
    "fps": 20,
    "state_names": [f"s{i}" for i in range(6)],
    "action_names": ["dx", "dy", "dz", "rx", "ry", "rz", "grip"],
    "cameras": ["agentview", "wrist"],
}


def open_store(path: Path) -> ZarrStore:
    return ZarrStore(ZarrStore.Options(root=str(path.parent)), path=path, create=False)


def source_store(tmp_path: Path, episode_factory, image: int = 16) -> Path:
    """Five episodes of three splits and two tasks, one failed, with the robot recorded."""
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="src")
    splits = ["train", "context", "train", "eval", "context"]
    with st.writer():
        for i, split in enumerate(splits):
            ep = episode_factory(T=9 + i, seed=i, task=["lift", "stack"][i % 2], split=split, image=image)
            ep.meta.success = i != 2
            ep.meta.extra = {"note": f"demo {i}"}
            st.episodes.append(ep)
        st.update_manifest(embodiment=RECORD)
    return tmp_path / "src"


def assert_same_metas(a: ZarrStore, b: ZarrStore) -> None:
    for x, y in zip(a.episodes.metas(), b.episodes.metas(), strict=True):
        assert (x.task, x.instruction, x.split, x.success, x.seed, x.source, x.extra) == (
            y.task,
            y.instruction,
            y.split,
            y.success,
            y.seed,
            y.source,
            y.extra,
        )


def test_image_mode_round_trip_restores_the_store(tmp_path, episode_factory):
    src = source_store(tmp_path, episode_factory)
    assert export_episodes(src, tmp_path / "ds") == 5
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["fps"] == 20 and isinstance(info["fps"], int) and info["robot_type"] == "ur5e"
    assert info["features"]["action"]["names"] == RECORD["action_names"]
    assert info["features"]["observation.state"]["names"] == RECORD["state_names"]
    ts = pq.read_table(tmp_path / "ds/data/chunk-000/file-000.parquet").column("timestamp").to_pylist()
    assert ts[:3] == pytest.approx([0, 0.05, 0.1])  # 20 fps, not 10

    # the split given to the import fills nothing: every episode carries its own
    r = import_episodes(tmp_path / "ds", tmp_path / "dst", format="lerobot", split="other")
    assert (r.imported, r.skipped) == (5, 0)
    a, b = open_store(src), open_store(tmp_path / "dst")
    assert [m.sha256 for m in b.episodes.metas()] == [m.sha256 for m in a.episodes.metas()]  # arrays exact
    assert_same_metas(a, b)
    assert [m.split for m in b.episodes.metas()] == ["train", "context", "train", "eval", "context"]
    assert b.manifest()["embodiment"] == RECORD

    # and once more: the second export is the first one again
    export_episodes(tmp_path / "dst", tmp_path / "ds2")
    for rel in ("meta/info.json", "meta/stats.json"):
        assert json.loads((tmp_path / "ds2" / rel).read_text()) == json.loads((tmp_path / "ds" / rel).read_text())
    again = import_episodes(tmp_path / "ds2", tmp_path / "dst", format="lerobot")
    assert (again.imported, again.skipped) == (0, 5) and len(open_store(tmp_path / "dst").episodes) == 5


VIDEO_ENCODERS = ["libsvtav1", "libx264", "libx265"]


@pytest.mark.parametrize("encoder", VIDEO_ENCODERS)
def test_video_mode_round_trip_within_codec_tolerance(tmp_path, episode_factory, encoder):
    if encoder not in available_encoders():
        pytest.skip(f"this PyAV build has no {encoder}")
    src = source_store(tmp_path, episode_factory, image=32)
    export_episodes(src, tmp_path / "ds", video=VideoOptions(encoder=encoder, crf=18))
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    feat = info["features"]["observation.images.agentview"]
    assert (
        feat["dtype"] == "video"
        and feat["info"]["video.codec"] == {"libsvtav1": "av1", "libx264": "h264", "libx265": "hevc"}[encoder]
    )
    assert info["video_path"] and (tmp_path / "ds/videos/observation.images.agentview/chunk-000/file-000.mp4").is_file()
    assert "observation.images.agentview" not in pq.read_schema(tmp_path / "ds/data/chunk-000/file-000.parquet").names

    import_episodes(tmp_path / "ds", tmp_path / "dst", format="lerobot")
    a, b = open_store(src), open_store(tmp_path / "dst")
    assert_same_metas(a, b)
    assert b.manifest()["embodiment"] == RECORD
    for i in range(5):
        x, y = a.episodes.get(i).data, b.episodes.get(i).data
        np.testing.assert_array_equal(x["action"], y["action"])
        np.testing.assert_array_equal(x["state"], y["state"])
        for cam in ("image.agentview", "image.wrist"):
            assert y[cam].shape == x[cam].shape
            err = np.abs(x[cam].astype(int) - y[cam].astype(int)).mean()
            assert err < 3.0, f"episode {i} {cam}: mean abs error {err:.2f} grey levels"
    # decoding is deterministic: the same dataset imported again adds nothing
    again = import_episodes(tmp_path / "ds", tmp_path / "dst", format="lerobot")
    assert (again.imported, again.skipped) == (0, 5)


def test_split_and_task_fill_only_episodes_that_carry_none(tmp_path, episode_factory):
    src = source_store(tmp_path, episode_factory)
    export_episodes(src, tmp_path / "ds")
    table = pq.read_table(tmp_path / "ds" / EPISODES_PATH)
    pq.write_table(table.drop_columns(["ravla/split", "ravla/task"]), tmp_path / "ds" / EPISODES_PATH)
    import_episodes(tmp_path / "ds", tmp_path / "dst", format="lerobot", split="context", task="pick")
    metas = open_store(tmp_path / "dst").episodes.metas()
    assert [m.split for m in metas] == ["context"] * 5 and {m.task for m in metas} == {"pick"}
    assert metas[1].instruction == "stack the block"


def test_export_without_a_known_fps_is_refused_and_writes_nothing(tmp_path, episode_factory):
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="old")
    with st.writer():
        st.episodes.append(episode_factory(T=6))
    with pytest.raises(RavlaError, match="the store records no fps.*--fps"):
        export_episodes(tmp_path / "old", tmp_path / "ds")
    assert not (tmp_path / "ds").exists()
    export_episodes(tmp_path / "old", tmp_path / "ds", fps=15, robot_type="so100")
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert (info["fps"], info["robot_type"]) == (15, "so100")


def test_a_dataset_of_another_fps_than_the_store_is_refused(tmp_path, episode_factory):
    src = source_store(tmp_path, episode_factory)
    export_episodes(src, tmp_path / "ds", fps=30)
    with pytest.raises(RavlaError, match="the dataset's fps is 30, the store's episodes have 20"):
        import_episodes(tmp_path / "ds", src, format="lerobot")
    assert len(open_store(src).episodes) == 5


SPEC = """
name: lerobot-rt
store: {{kind: zarr, root: {root}}}
embodiment: {{kind: ur5e, image_size: 32}}
tasks: {{train: [press-button], held_out: [close-drawer]}}
source: {{kind: scripted, demos_per_task: 1}}
context: {{demos_per_task: 1}}
"""


@pytest.mark.slow
def test_a_collected_store_exports_its_embodiments_fps_names_and_splits(tmp_path):
    """collect records the embodiment's spec; the export writes it: the twin's 10 Hz, not a guess."""
    import ravla
    from ravla_ur5e.env import ACTION_NAMES, STATE_NAMES

    p = tmp_path / "spec.yaml"
    p.write_text(SPEC.format(root=tmp_path / "stores"))
    spec = ravla.load_spec(p, [])
    ravla.compose(spec, until="collect")
    store = tmp_path / "stores/lerobot-rt"
    export_episodes(store, tmp_path / "ds", video=VideoOptions(encoder=available_encoders()[0], crf=20))
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert (info["fps"], info["robot_type"]) == (10, "ur5e")
    assert info["features"]["action"]["names"] == list(ACTION_NAMES)
    assert info["features"]["observation.state"]["names"] == list(STATE_NAMES)
    import_episodes(tmp_path / "ds", tmp_path / "back", format="lerobot")
    a, b = open_store(store), open_store(tmp_path / "back")
    assert sorted(m.split for m in b.episodes.metas()) == ["context", "train"]
    assert_same_metas(a, b)
    assert b.manifest()["embodiment"] == a.manifest()["embodiment"]
