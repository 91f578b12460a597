"""A video-mode LeRobot v3 dataset made the way LeRobot makes one — each episode encoded on its own
(PyAV, LeRobot's encoder settings), then appended to its camera's MP4 by remuxing with a time
offset, a new file when one is full, episodes' from/to timestamps in the episodes table — imports
with the frames that were encoded; what cannot be decoded is a one-line error naming the file."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ravla.data import lerobot_video
from ravla.data.lerobot import read_lerobot
from ravla.errors import RavlaError
from ravla.store.interchange import import_episodes
from ravla.store.zarr_store import ZarrStore

FPS = 30
H, W = 48, 64
CODECS = {"libsvtav1": "av1", "libx264": "h264", "libx265": "hevc"}  # LeRobot writes AV1 unless told


def frames_of(e: int, T: int) -> np.ndarray:
    """A smooth scene with a moving bright square: what a camera sees, not noise."""
    yy, xx = np.mgrid[0:H, 0:W]
    out = np.zeros((T, H, W, 3), np.uint8)
    for t in range(T):
        out[t, ..., 0] = (xx * 3 + t * 4 + e * 20) % 256
        out[t, ..., 1] = (yy * 4 + e * 30) % 256
        out[t, ..., 2] = 120
        x = 4 + 2 * t
        out[t, 10:22, x : x + 12] = (250, 240, 30)
    return out


def encode_episode(frames: np.ndarray, path: Path, encoder: str, crf: int) -> None:
    """As LeRobot's encode_video_frames: add_stream(vcodec, fps, options), yuv420p, g 2."""
    options = {"g": "2", "crf": str(crf)}
    if encoder == "libsvtav1":
        options["preset"] = "12"  # LeRobot's default
    if encoder == "libx265":
        options["x265-params"] = "log-level=error"
    with lerobot_video.scheduling_kept(), av.open(str(path), "w") as out:
        s = out.add_stream(encoder, FPS, options=options)
        s.pix_fmt, s.width, s.height = "yuv420p", W, H
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)


def duration_s(path: Path) -> float:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return float(s.duration * s.time_base)


def concatenate(parts: list[Path], dest: Path) -> None:
    """As LeRobot's concatenate_video_files: FFmpeg's concat demuxer over the episode files, packets
    remuxed into one MP4 (no re-encode), each part shifted by the duration of those before it."""
    listing = dest.with_suffix(".ffconcat")
    listing.write_text("ffconcat version 1.0\n" + "".join(f"file '{p.resolve()}'\n" for p in parts))
    with (
        av.open(str(listing), "r", format="concat", options={"safe": "0"}) as src,
        av.open(str(dest), "w", options={"movflags": "faststart"}) as out,
    ):
        istream = src.streams.video[0]
        ostream = out.add_stream_from_template(template=istream, opaque=True)
        ostream.time_base = istream.time_base
        for packet in src.demux(istream):
            if packet.dts is None:
                continue
            packet.stream = ostream
            out.mux(packet)
    listing.unlink()


def lerobot_video_dataset(root: Path, encoder: str, *, lengths=(12, 9, 10), per_file=2, crf=18) -> dict:
    """Three episodes, one camera, two video files (episodes 0-1, then 2), two data files."""
    tmp = root / "tmp"
    tmp.mkdir(parents=True)
    key = "observation.images.top"
    frames = {e: frames_of(e, T) for e, T in enumerate(lengths)}
    ep_rows, file_parts = [], {}
    for e, _T in enumerate(lengths):
        encode_episode(frames[e], tmp / f"ep{e}.mp4", encoder, crf)
        file_parts.setdefault(e // per_file, []).append(e)
    for f, eps in file_parts.items():
        dest = root / f"videos/{key}/chunk-000/file-{f:03d}.mp4"
        dest.parent.mkdir(parents=True, exist_ok=True)
        concatenate([tmp / f"ep{e}.mp4" for e in eps], dest)
    rng = np.random.default_rng(0)
    index = 0
    data = []
    for f, eps in file_parts.items():
        start = 0.0
        for e in eps:
            T = lengths[e]
            dur = duration_s(tmp / f"ep{e}.mp4")
            ep_rows.append(
                {
                    "episode_index": e,
                    "tasks": [f"put the cube in bin {e % 2}"],
                    "length": T,
                    "data/chunk_index": 0,
                    "data/file_index": e // 2,
                    "dataset_from_index": index,
                    "dataset_to_index": index + T,
                    f"videos/{key}/chunk_index": 0,
                    f"videos/{key}/file_index": f,
                    f"videos/{key}/from_timestamp": start,
                    f"videos/{key}/to_timestamp": start + dur,
                    "stats/action/mean": [0.0] * 6,  # LeRobot's per-episode stats, ignored
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                }
            )
            start += dur
            data.append(
                {
                    "observation.state": rng.normal(size=(T, 6)).astype(np.float32).tolist(),
                    "action": rng.normal(size=(T, 6)).astype(np.float32).tolist(),
                    "timestamp": (np.arange(T) / FPS).astype(np.float32).tolist(),
                    "frame_index": list(range(T)),
                    "episode_index": [e] * T,
                    "index": list(range(index, index + T)),
                    "task_index": [e % 2] * T,
                }
            )
            index += T
    for d in sorted({e // 2 for e in range(len(lengths))}):  # episodes 0-1 in file-000, 2 in file-001
        rows = [x for x in data if x["episode_index"][0] // 2 == d]
        cols = {k: sum((r[k] for r in rows), []) for k in rows[0]}
        table = pa.table(
            {
                "observation.state": pa.array(cols["observation.state"], pa.list_(pa.float32(), 6)),
                "action": pa.array(cols["action"], pa.list_(pa.float32(), 6)),
                "timestamp": pa.array(cols["timestamp"], pa.float32()),
                **{k: pa.array(cols[k], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")},
            }
        )
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / f"data/chunk-000/file-{d:03d}.parquet")
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(
        pa.table({"task_index": [0, 1], "task": ["put the cube in bin 0", "put the cube in bin 1"]}),
        root / "meta/tasks.parquet",
    )
    names = [
        "shoulder_pan.pos",
        "shoulder_lift.pos",
        "elbow_flex.pos",
        "wrist_flex.pos",
        "wrist_roll.pos",
        "gripper.pos",
    ]
    info = {
        "codebase_version": "v3.0",
        "robot_type": "so100_follower",
        "total_episodes": len(lengths),
        "total_frames": index,
        "total_tasks": 2,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": FPS,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            "action": {"dtype": "float32", "shape": [6], "names": names},
            "observation.state": {"dtype": "float32", "shape": [6], "names": names},
            key: {
                "dtype": "video",
                "shape": [H, W, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": H,
                    "video.width": W,
                    "video.codec": CODECS[encoder],
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": FPS,
                    "video.channels": 3,
                    "has_audio": False,
                },
            },
            **{
                k: {"dtype": d, "shape": [1], "names": None}
                for k, d in (
                    ("timestamp", "float32"),
                    ("frame_index", "int64"),
                    ("episode_index", "int64"),
                    ("index", "int64"),
                    ("task_index", "int64"),
                )
            },
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    for p in tmp.iterdir():
        p.unlink()
    tmp.rmdir()
    return frames


def reference_decode(path: Path) -> np.ndarray:
    """Every frame of the file, decoded front to back by PyAV's default decoder."""
    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


@pytest.mark.parametrize("encoder", list(CODECS))
def test_a_lerobot_video_dataset_imports_with_the_encoded_frames(tmp_path, encoder):
    if encoder not in lerobot_video.available_encoders():
        pytest.skip(f"this PyAV build has no {encoder}")
    ds = tmp_path / "ds"
    frames = lerobot_video_dataset(ds, encoder)
    eps = list(read_lerobot(ds, split="context"))
    assert [len(e) for e in eps] == [12, 9, 10]
    ref = np.concatenate(
        [reference_decode(ds / f"videos/observation.images.top/chunk-000/file-{f:03d}.mp4") for f in (0, 1)]
    )
    got = np.concatenate([e.data["image.top"] for e in eps])
    np.testing.assert_array_equal(got, ref)  # the frames the decoder gives, each at its own time
    for e, ep in enumerate(eps):
        err = np.abs(ep.data["image.top"].astype(int) - frames[e].astype(int)).mean()
        assert err < 3.0, f"episode {e}: mean abs error {err:.2f} grey levels against what was encoded"
        assert ep.meta.split == "context" and ep.meta.instruction == f"put the cube in bin {e % 2}"
        assert ep.meta.task == f"put-the-cube-in-bin-{e % 2}"

    r = import_episodes(ds, tmp_path / "st", format="lerobot", split="context")
    assert (r.imported, r.skipped) == (3, 0)
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st")
    rec = st.manifest()["embodiment"]
    assert (rec["fps"], rec["robot_type"], rec["cameras"]) == (30, "so100_follower", ["top"])
    assert rec["action_names"][0] == "shoulder_pan.pos"
    again = import_episodes(ds, tmp_path / "st", format="lerobot")
    assert (again.imported, again.skipped) == (0, 3) and len(st.episodes) == 3


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file() and p.name != ".writer.lock"}


def test_a_codec_this_build_cannot_decode_is_one_line_naming_file_and_codec(tmp_path):
    ds = tmp_path / "ds"
    lerobot_video_dataset(ds, "libx264")
    bad = ds / "videos/observation.images.top/chunk-000/file-001.mp4"
    bad.write_bytes(bad.read_bytes().replace(b"avc1", b"zzzz"))  # a codec tag FFmpeg does not know
    cmd = [
        sys.executable,
        "-m",
        "ravla.cli",
        "buffer",
        "import",
        str(ds),
        "--store",
        str(tmp_path / "st"),
        "--format",
        "lerobot",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(bad) in " ".join(r.stderr.split()) or str(bad) in r.stderr.replace("\n", "")
    assert "no decoder" in lines[0] and "h264" in lines[0] and "episode 2, camera top" in lines[0]
    assert not (tmp_path / "st").exists()


def test_av1_encoding_leaves_the_callers_scheduling_as_it_was(tmp_path):
    """SVT-AV1 run as root makes its caller SCHED_FIFO 99 unless ravla puts it back (a CI hang)."""
    if "libsvtav1" not in lerobot_video.available_encoders():
        pytest.skip("this PyAV build has no AV1 encoder")
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    w = lerobot_video.VideoWriter(tmp_path / "a.mp4", fps=10, size=(H, W))
    w.add(frames_of(0, 6))
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    w.close()
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    with av.open(str(tmp_path / "a.mp4")) as c:
        assert c.streams.video[0].codec_context.name in ("libdav1d", "libaom-av1", "av1")


def test_av1_without_a_software_decoder_is_refused_naming_the_codec(tmp_path, monkeypatch):
    if "libsvtav1" not in lerobot_video.available_encoders():
        pytest.skip("this PyAV build has no AV1 encoder")
    ds = tmp_path / "ds"
    lerobot_video_dataset(ds, "libsvtav1", lengths=(6, 6), per_file=2)
    # a PyAV build without libdav1d or libaom: only FFmpeg's hardware-only av1 decoder would be left
    monkeypatch.setitem(lerobot_video.DECODERS, "av1", ("libdav1d-absent",))
    with pytest.raises(RavlaError, match=r"file-000.mp4: episode 0, camera top: no decoder for codec 'av1'"):
        list(read_lerobot(ds))


def test_a_missing_video_file_or_frame_imports_nothing(tmp_path):
    ds = tmp_path / "ds"
    lerobot_video_dataset(ds, "libx264")
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st")
    import_episodes(ds, tmp_path / "st", format="lerobot")
    before = _tree(tmp_path / "st")
    ds2 = tmp_path / "ds2"
    lerobot_video_dataset(ds2, "libx264", lengths=(7, 8, 6))
    eps = ds2 / "meta/episodes/chunk-000/file-000.parquet"
    good = pq.read_table(eps)
    rows = good.to_pylist()
    rows[1]["videos/observation.images.top/from_timestamp"] += 0.5 / FPS  # half a frame late
    pq.write_table(pa.Table.from_pylist(rows), eps)
    with pytest.raises(RavlaError, match=r"file-000.mp4: episode 1, camera top: no frame at"):
        import_episodes(ds2, tmp_path / "st", format="lerobot")
    pq.write_table(good, eps)
    (ds2 / "videos/observation.images.top/chunk-000/file-001.mp4").unlink()
    with pytest.raises(RavlaError, match=r"file-001.mp4: episode 2, camera top: missing video file"):
        import_episodes(ds2, tmp_path / "st", format="lerobot")
    assert _tree(tmp_path / "st") == before and len(st.episodes) == 3


@pytest.mark.parametrize("outside", ["relative", "absolute"])
def test_a_video_path_leading_outside_the_dataset_is_refused_naming_the_field(tmp_path, outside):
    ds = tmp_path / "ds"
    lerobot_video_dataset(ds, "libx264")
    # the same videos, but outside the dataset: an import that followed the template would succeed
    (tmp_path / "elsewhere").mkdir()
    (ds / "videos").rename(tmp_path / "elsewhere/videos")
    info = json.loads((ds / "meta/info.json").read_text())
    template = info["video_path"]
    base = "../elsewhere/" if outside == "relative" else f"{tmp_path}/elsewhere/"
    info["video_path"] = base + template
    (ds / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(RavlaError, match=r"meta/info.json: 'video_path' \(episode 0, camera top\) gives .*outside"):
        import_episodes(ds, tmp_path / "st", format="lerobot")
    assert not (tmp_path / "st").exists()


@pytest.mark.parametrize("encoder", ["libx264", "libsvtav1"])
def test_a_timestamp_past_the_end_of_a_video_is_named_as_such_not_as_a_codec_failure(tmp_path, encoder):
    ds = tmp_path / "ds"
    lerobot_video_dataset(ds, encoder)
    eps = ds / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(eps).to_pylist()
    rows[1]["videos/observation.images.top/from_timestamp"] += 100.0
    pq.write_table(pa.Table.from_pylist(rows), eps)
    duration = duration_s(ds / "videos/observation.images.top/chunk-000/file-000.mp4")
    with pytest.raises(RavlaError) as exc:
        import_episodes(ds, tmp_path / "st", format="lerobot")
    assert re.search(
        rf"file-000.mp4: episode 1, camera top: timestamp 10\d\.\d+ s is past the end of the file "
        rf"\(its duration is {duration:.4f} s\)$",
        str(exc.value),
    ), str(exc.value)
    assert not (tmp_path / "st").exists()
