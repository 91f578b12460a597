"""LeRobotDataset v3 read and written with pyarrow and PyAV; no lerobot dependency.

    meta/info.json                              codebase_version v3.0, fps, robot_type, features, paths
    meta/stats.json                             per feature mean, std, min, max, count, q01 … q99
                                                (ravla.data.lerobot_stats: as lerobot computes them)
    meta/tasks.parquet                          task (pandas index) → task_index
    meta/episodes/chunk-XXX/file-YYY.parquet    one row per episode: index, tasks, length, from/to rows,
                                                per video camera its file and from/to timestamps,
                                                the episode's stats/<feature>/<stat>
    data/chunk-XXX/file-YYY.parquet             one row per frame; in image mode frames as PNG bytes
    videos/<key>/chunk-XXX/file-YYY.mp4         video mode: a camera's episodes one after the other

Image mode is lossless; video mode is as close as its codec (ravla.data.lerobot_video). ravla's own
per-episode metadata (task id, split, success, seed, source, extra) rides in ``ravla/*`` columns of
the episodes table, which LeRobot ignores; a dataset without them gets task ids from its
instructions, the split the import is given, and success unknown (None): LeRobot records none.
"""

from __future__ import annotations

import io
import json
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from ravla.data.episode import IMAGE_PREFIX, Episode, EpisodeMeta, check_episode
from ravla.data.lerobot_stats import STAT_NAMES, DatasetStats, episode_stats
from ravla.data.lerobot_stats import columns as stats_columns
from ravla.data.lerobot_video import VideoReader, VideoWriter
from ravla.errors import RavlaError
from ravla.registry import Options

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
LE_IMAGE = "observation.images."
# ravla's own per-episode columns of the episodes table (LeRobot ignores them)
RAVLA_COLUMNS = ("task", "split", "success", "seed", "source", "extra")
NUMERIC = ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index")


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:80] or "task"


def _pandas_meta(index: str, columns: list[tuple[str, str, str]]) -> bytes:
    """Pandas metadata making ``index`` the DataFrame index, as ``DataFrame.to_parquet`` writes it."""
    cols = [
        {"name": n, "field_name": n, "pandas_type": pt, "numpy_type": nt, "metadata": None} for n, pt, nt in columns
    ]
    return json.dumps(
        {
            "index_columns": [index],
            "column_indexes": [],
            "columns": cols,
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3",
        }
    ).encode()


@dataclass
class VideoOptions:
    """How ``write_lerobot`` encodes cameras as video (LeRobot's defaults: SVT-AV1, crf 30, g 2)."""

    encoder: str = "libsvtav1"  # libsvtav1 | libx264 | libx265 (what the PyAV build has)
    crf: int = 30  # LeRobot's default; lower is closer to the frames and larger
    gop: int = 2  # keyframe interval, LeRobot's default: frames decode after a short seek
    pix_fmt: str = "yuv420p"


def _fps_value(fps: float) -> int | float:
    return int(fps) if float(fps).is_integer() else float(fps)  # LeRobot's info.json has an integer fps


def write_lerobot(
    episodes: Sequence[Episode],
    dest: Path,
    *,
    fps: float,
    robot_type: str | None = None,
    state_names: Any = None,
    action_names: Any = None,
    video: VideoOptions | None = None,
) -> int:
    """Write episodes as a LeRobot v3 dataset at ``dest`` (must not exist or be empty): frames as PNG
    in the data parquet (``video=None``, lossless) or as one MP4 per camera (``video``)."""
    dest = Path(dest)
    if dest.exists() and any(dest.iterdir()):
        raise RavlaError("destination exists and is not empty", where=str(dest))
    if not episodes:
        raise RavlaError("no episodes to export")
    if not fps or fps <= 0:
        raise RavlaError(f"fps must be positive, got {fps}", where="--fps")
    first = episodes[0]
    cams = first.cameras
    tasks: dict[str, int] = {}
    cols: dict[str, list[Any]] = {
        k: []
        for k in ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index")
    }
    if video is None:
        for c in cams:
            cols[LE_IMAGE + c] = []
    ep_keys = [
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
    ]
    if video is not None:
        for c in cams:
            ep_keys += [
                f"videos/{LE_IMAGE + c}/{k}" for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
            ]
    # lerobot's per-episode statistics, one column per feature and statistic, as it orders them
    stat_features = ["observation.state", "action", *(LE_IMAGE + c for c in cams), *NUMERIC[2:]]
    ep_keys += [f"stats/{f}/{s}" for f in stat_features for s in STAT_NAMES]
    ep_keys += ["meta/episodes/chunk_index", "meta/episodes/file_index"] + [f"ravla/{k}" for k in RAVLA_COLUMNS]
    ep_rows: dict[str, list[Any]] = {k: [] for k in ep_keys}
    writers: dict[str, VideoWriter] = {}
    if video is not None:
        for c in cams:
            H, W = first.image(c).shape[1:3]
            writers[c] = VideoWriter(
                dest / VIDEO_PATH.format(video_key=LE_IMAGE + c, chunk_index=0, file_index=0),
                fps=fps,
                size=(H, W),
                encoder=video.encoder,
                crf=video.crf,
                gop=video.gop,
                pix_fmt=video.pix_fmt,
            )
    stats = DatasetStats()
    index = 0
    try:
        for e, ep in enumerate(episodes):
            T = len(ep)
            ti = tasks.setdefault(ep.meta.instruction, len(tasks))
            cols["observation.state"].extend(ep.data["state"].astype(np.float32).tolist())
            cols["action"].extend(ep.data["action"].astype(np.float32).tolist())
            cols["timestamp"].extend((np.arange(T) / fps).astype(np.float32).tolist())
            cols["frame_index"].extend(range(T))
            cols["episode_index"].extend([e] * T)
            cols["index"].extend(range(index, index + T))
            cols["task_index"].extend([ti] * T)
            row: dict[str, Any] = {
                "episode_index": e,
                "tasks": [ep.meta.instruction],
                "length": T,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": index,
                "dataset_to_index": index + T,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
            for c in cams:
                if video is None:
                    cols[LE_IMAGE + c].extend({"bytes": _png(f), "path": None} for f in ep.image(c))
                else:
                    a, b = writers[c].add(ep.image(c))
                    key = f"videos/{LE_IMAGE + c}"
                    row.update(
                        {
                            f"{key}/chunk_index": 0,
                            f"{key}/file_index": 0,
                            f"{key}/from_timestamp": a / fps,
                            f"{key}/to_timestamp": b / fps,
                        }
                    )
            # what lerobot's save_episode computes its statistics from: the frames as given, the
            # timestamps frame_index / fps in float64, the indices int64
            ep_data: dict[str, np.ndarray] = {
                "observation.state": ep.data["state"].astype(np.float32),
                "action": ep.data["action"].astype(np.float32),
                **{LE_IMAGE + c: ep.image(c) for c in cams},
                "timestamp": np.arange(T) / fps,
                "frame_index": np.arange(T, dtype=np.int64),
                "episode_index": np.full(T, e, dtype=np.int64),
                "index": np.arange(index, index + T, dtype=np.int64),
                "task_index": np.full(T, ti, dtype=np.int64),
            }
            ep_stats = episode_stats(ep_data, [LE_IMAGE + c for c in cams])
            stats.add(ep_stats)
            row.update(stats_columns(ep_stats))
            m = ep.meta
            row.update(
                {
                    "ravla/task": m.task,
                    "ravla/split": m.split,
                    "ravla/success": None if m.success is None else bool(m.success),
                    "ravla/seed": m.seed,
                    "ravla/source": m.source,
                    "ravla/extra": json.dumps(m.extra, sort_keys=True, default=str),
                }
            )
            for k in ep_keys:
                ep_rows[k].append(row[k])
            index += T
    finally:
        for w in writers.values():
            w.close()
    S, A = first.data["state"].shape[1], first.data["action"].shape[1]
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    fields = [
        pa.field("observation.state", pa.list_(pa.float32(), S)),
        pa.field("action", pa.list_(pa.float32(), A)),
        pa.field("timestamp", pa.float32()),
        pa.field("frame_index", pa.int64()),
        pa.field("episode_index", pa.int64()),
        pa.field("index", pa.int64()),
        pa.field("task_index", pa.int64()),
    ] + ([pa.field(LE_IMAGE + c, image_type) for c in cams] if video is None else [])
    table = pa.table({f.name: pa.array(cols[f.name], type=f.type) for f in fields}, schema=pa.schema(fields))
    (dest / "data/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(table, dest / DATA_PATH.format(chunk_index=0, file_index=0))
    (dest / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    ep_types = {"ravla/success": pa.bool_()}  # a column of unknowns is still a boolean column
    pq.write_table(pa.table({k: pa.array(v, type=ep_types.get(k)) for k, v in ep_rows.items()}), dest / EPISODES_PATH)
    names = list(tasks)
    task_table = pa.table(
        {"task_index": pa.array([tasks[n] for n in names], pa.int64()), "task": pa.array(names, pa.string())}
    )
    task_table = task_table.replace_schema_metadata(
        {b"pandas": _pandas_meta("task", [("task_index", "int64", "int64"), ("task", "unicode", "object")])}
    )
    pq.write_table(task_table, dest / "meta/tasks.parquet")
    features: dict[str, Any] = {
        "observation.state": {"dtype": "float32", "shape": [S], "names": state_names},
        "action": {"dtype": "float32", "shape": [A], "names": action_names},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    for c in cams:
        H, W = first.image(c).shape[1:3]
        features[LE_IMAGE + c] = {
            "dtype": "image" if video is None else "video",
            "shape": [H, W, 3],
            "names": ["height", "width", "channels"],
        }
        if video is not None:
            features[LE_IMAGE + c]["info"] = writers[c].info()
    info = {
        "codebase_version": "v3.0",
        "robot_type": robot_type,
        "total_episodes": len(episodes),
        "total_frames": index,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": _fps_value(fps),
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video is not None else None,
        "features": features,
    }
    (dest / "meta/info.json").write_text(json.dumps(info, indent=2))
    (dest / "meta/stats.json").write_text(json.dumps(stats.json(), indent=2))
    return len(episodes)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise RavlaError(f"not UTF-8 text (byte {exc.start})", where=str(path)) from None
    except json.JSONDecodeError as exc:
        raise RavlaError(f"corrupted JSON ({exc.msg} at line {exc.lineno})", where=str(path)) from None


def _read_parquet(path: Path) -> pa.Table:
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise RavlaError(f"unreadable parquet file ({type(exc).__name__}: {exc})", where=str(path)) from None


def _feature_shape(features: dict[str, Any], key: str, where: str) -> tuple[int, ...]:
    try:
        return tuple(int(d) for d in features[key]["shape"])
    except (KeyError, TypeError, ValueError):
        raise RavlaError(f"feature '{key}' has no shape (a list of ints)", where=where) from None


def _decode_png(raw: Any, where: str) -> np.ndarray:
    try:
        data = raw["bytes"]
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    except Exception as exc:  # PIL raises several types for a corrupt image
        raise RavlaError(f"corrupt image ({type(exc).__name__}: {exc})", where=where) from None


def read_info(root: Path) -> dict[str, Any]:
    """``meta/info.json`` of a LeRobot v3 dataset, checked: its version, features, state and action."""
    root = Path(root)
    info_path = root / "meta/info.json"
    if not info_path.is_file():
        raise RavlaError("not a LeRobot v3 dataset (no meta/info.json)", where=str(root))
    info = _read_json(info_path)
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise RavlaError(
            f"LeRobot dataset version {info.get('codebase_version')!r}; ravla reads v3.x", where=str(info_path)
        )
    features = info.get("features", {})
    if not isinstance(features, dict):
        raise RavlaError("'features' is not a map", where=str(info_path))
    for key in ("observation.state", "action"):
        if key not in features:
            raise RavlaError(f"missing feature '{key}'", where=str(info_path))
    return info


def embodiment_of(info: dict[str, Any]) -> dict[str, Any]:
    """What a dataset says of its robot, as a store records it (``manifest.json`` ``embodiment``)."""
    f = info["features"]
    return {
        "robot_type": info.get("robot_type"),
        "fps": info.get("fps"),
        "state_names": f["observation.state"].get("names"),
        "action_names": f["action"].get("names"),
        "cameras": sorted(k[len(LE_IMAGE) :] for k in f if k.startswith(LE_IMAGE)),
    }


def read_lerobot(root: Path, *, split: str = "train", task: str | None = None) -> Iterator[Episode]:
    """Episodes of a LeRobot v3 dataset, image or video mode; a missing key, a ragged or inconsistent
    episode, shapes that disagree with ``info.json``, an episode index with gaps or repeats, a video
    frame missing or undecodable are an error. ``split`` and ``task`` fill in episodes that carry no
    ravla split or task id (a dataset not written by ravla); ravla's own columns win."""
    root = Path(root)
    info = read_info(root)
    info_path = root / "meta/info.json"
    features = info["features"]
    cams = [k[len(LE_IMAGE) :] for k in features if k.startswith(LE_IMAGE)]
    video = [c for c in cams if features[LE_IMAGE + c].get("dtype") == "video"]
    if video and not isinstance(info.get("video_path"), str):
        raise RavlaError(
            f"camera(s) {', '.join(video)} are video but there is no 'video_path' template", where=str(info_path)
        )
    shapes = {
        "state": _feature_shape(features, "observation.state", str(info_path)),
        "action": _feature_shape(features, "action", str(info_path)),
    }
    for c in cams:
        shapes[IMAGE_PREFIX + c] = _feature_shape(features, LE_IMAGE + c, str(info_path))
    ep_files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
    if not ep_files:
        raise RavlaError("missing episodes table", where=str(root / EPISODES_PATH))
    ep_path = ep_files[0]
    eps = [row for p in ep_files for row in _read_parquet(p).to_pylist()]
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not data_files:
        raise RavlaError("no data parquet files", where=str(root / "data"))
    tables = [_read_parquet(p) for p in data_files]
    try:
        table = pa.concat_tables(tables)
    except pa.ArrowException as exc:
        raise RavlaError(f"data files disagree in their columns ({exc})", where=str(root / "data")) from None
    need = ["observation.state", "action", "episode_index"] + [LE_IMAGE + c for c in cams if c not in video]
    need += ["timestamp"] if video else []
    for key in need:
        if key not in table.column_names:
            raise RavlaError(f"data table has no column '{key}'", where=str(data_files[0]))
    for c in video:
        for k in ("chunk_index", "file_index", "from_timestamp"):
            col = f"videos/{LE_IMAGE + c}/{k}"
            if eps and col not in eps[0]:
                raise RavlaError(f"episodes table has no column '{col}' (camera {c} is video)", where=str(ep_path))
    _check_episode_index(eps, table, info, ep_path, info_path)
    eps.sort(key=lambda r: int(r["episode_index"]))
    ep_index = np.asarray(table.column("episode_index").to_numpy())
    frame_index = np.asarray(table.column("frame_index").to_numpy()) if "frame_index" in table.column_names else None
    readers: dict[str, VideoReader] = {}  # one open file per camera: episodes are read in file order
    try:
        for row in eps:
            yield _episode(
                root, row, info, table, ep_index, frame_index, cams, video, shapes, readers, split=split, task=task
            )
    finally:
        for r in readers.values():
            r.close()
    if "total_frames" in info and info["total_frames"] != table.num_rows:
        raise RavlaError(
            f"meta/info.json says total_frames {info['total_frames']}, the data holds {table.num_rows}",
            where=str(info_path),
        )


def _episode(
    root: Path,
    row: dict[str, Any],
    info: dict[str, Any],
    table: pa.Table,
    ep_index: np.ndarray,
    frame_index: np.ndarray | None,
    cams: list[str],
    video: list[str],
    shapes: dict[str, tuple[int, ...]],
    readers: dict[str, VideoReader],
    *,
    split: str,
    task: str | None,
) -> Episode:
    e = int(row["episode_index"])
    sel = np.flatnonzero(ep_index == e)
    where = f"{root} (episode {e})"
    if len(sel) != int(row["length"]):
        raise RavlaError(f"episodes table says {row['length']} frames, data has {len(sel)}", where=where)
    if len(sel) and sel[-1] - sel[0] + 1 != len(sel):
        raise RavlaError(
            "its frames are not contiguous in the data table (rows of other episodes between)", where=where
        )
    if frame_index is not None and not np.array_equal(frame_index[sel], np.arange(len(sel))):
        raise RavlaError(
            "frame_index does not count 0, 1, 2, ... (frames missing, repeated or out of order)", where=where
        )
    part = table.take(pa.array(sel))
    try:
        data = {
            "state": np.asarray(part.column("observation.state").to_pylist(), dtype=np.float32),
            "action": np.asarray(part.column("action").to_pylist(), dtype=np.float32),
        }
    except (ValueError, TypeError) as exc:  # ragged lists
        raise RavlaError(f"state or action rows of different lengths ({exc})", where=where) from None
    for c in cams:
        if c in video:
            data[IMAGE_PREFIX + c] = _video_frames(root, row, info, c, part, readers, shapes[IMAGE_PREFIX + c])
            continue
        frames = [
            _decode_png(x, f"{where}, camera {c}, frame {t}")
            for t, x in enumerate(part.column(LE_IMAGE + c).to_pylist())
        ]
        data[IMAGE_PREFIX + c] = np.stack(frames).astype(np.uint8) if frames else np.zeros((0, 0, 0, 3), np.uint8)
    for key, want in shapes.items():
        got = tuple(data[key].shape[1:])
        if got != want:
            raise RavlaError(f"'{key}' is {got} per step, meta/info.json says {want}", where=where)
    instruction = (row.get("tasks") or [""])[0]
    extra = {"lerobot_episode": e}
    if row.get("ravla/extra"):
        try:
            extra = json.loads(row["ravla/extra"])
        except json.JSONDecodeError:
            raise RavlaError("its ravla/extra column is not JSON", where=where) from None
    meta = EpisodeMeta(
        task=row.get("ravla/task") or task or _slug(instruction),
        instruction=instruction,
        source=row.get("ravla/source") or "lerobot",
        split=row.get("ravla/split") or split,
        success=bool(row["ravla/success"]) if row.get("ravla/success") is not None else None,  # unknown
        seed=row.get("ravla/seed"),
        extra=extra,
    )
    ep = Episode(data, meta)
    check_episode(ep, where=where)
    return ep


def _video_frames(
    root: Path,
    row: dict[str, Any],
    info: dict[str, Any],
    cam: str,
    part: pa.Table,
    readers: dict[str, VideoReader],
    shape: tuple[int, ...],
) -> np.ndarray:
    """The episode's frames of camera ``cam``: those at from_timestamp + timestamp of its data rows."""
    key = LE_IMAGE + cam
    e = int(row["episode_index"])
    try:
        chunk, file = int(row[f"videos/{key}/chunk_index"]), int(row[f"videos/{key}/file_index"])
        start = float(row[f"videos/{key}/from_timestamp"])
        rel = info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
    except (TypeError, ValueError, KeyError, IndexError) as exc:
        raise RavlaError(
            f"camera {cam}: no video file for it ({type(exc).__name__}: {exc})", where=f"{root} (episode {e})"
        ) from None
    path = _inside(root, rel, f"'video_path' (episode {e}, camera {cam})", root / "meta/info.json")
    times = start + np.asarray(part.column("timestamp").to_numpy(), dtype=np.float64)
    try:
        reader = readers.get(cam)
        if reader is None or reader.path != path:
            if reader is not None:
                reader.close()
                del readers[cam]
            codec = (info["features"][key].get("info") or {}).get("video.codec")
            reader = readers[cam] = VideoReader(path, codec_hint=codec)
        return reader.frames(times, size=(int(shape[0]), int(shape[1])))
    except RavlaError as exc:  # name the episode and camera beside the file
        said = str(exc)[len(exc.where) + 2 :] if exc.where else str(exc)
        raise RavlaError(f"episode {e}, camera {cam}: {said}", where=exc.where) from None


def _inside(root: Path, rel: str, field: str, where: Path) -> Path:
    """``root / rel`` for a path read from the dataset's metadata, refused if it leads outside the
    dataset (absolute, or climbing out with ``..``): an import reads the dataset and nothing else.
    Checked on the path as written, not resolved, so a dataset whose files are symlinks (a Hugging
    Face cache snapshot) still reads."""
    parts = Path(rel).parts
    if Path(rel).is_absolute() or os.path.normpath(rel).split(os.sep)[0] == ".." or not parts:
        raise RavlaError(
            f"{field} gives {rel!r}, a path outside the dataset; paths in the metadata are relative to its root",
            where=str(where),
        )
    return root / rel


def _check_episode_index(
    eps: list[dict[str, Any]], table: pa.Table, info: dict[str, Any], where: Path, info_path: Path
) -> None:
    """Episode indices 0..N-1, each once, in the episodes table and the data; totals as info.json says."""
    raw = [row.get("episode_index") for row in eps]
    index = [i for i in raw if isinstance(i, int)]
    if len(index) != len(raw):
        raise RavlaError("an episode row has no integer episode_index", where=str(where))
    seen: set[int] = set()
    for i in index:
        if i in seen:
            raise RavlaError(f"episode {i} appears twice in the episodes table", where=str(where))
        seen.add(i)
    missing = sorted(set(range(len(index))) - seen)
    if missing:
        raise RavlaError(
            f"the episode index has a gap: episode {missing[0]} is missing "
            f"({len(index)} rows, indices {min(index)}..{max(index)})",
            where=str(where),
        )
    in_data = set(np.unique(np.asarray(table.column("episode_index").to_numpy())).tolist())
    stray = sorted(in_data - seen)
    if stray:
        raise RavlaError(
            f"the data has frames of episode {stray[0]}, which the episodes table does not list", where=str(where)
        )
    for key, got in (("total_episodes", len(index)),):
        if key in info and info[key] != got:
            raise RavlaError(f"meta/info.json says {key} {info[key]}, the dataset holds {got}", where=str(info_path))


class LeRobotSource:
    """``source: {kind: lerobot, path: DIR}``: episodes from a LeRobot v3 dataset (image or video mode)."""

    class Options(Options):
        path: str  # dataset root (with meta/info.json), or a Hugging Face Hub dataset id (lerobot/pusht)

    def __init__(self, options: LeRobotSource.Options, **_: Any):
        self.options = options
        self._stats: dict[str, dict[str, int]] = {}

    def episodes(self, tasks: list[str], *, split: str, per_task: int, seed_base: int) -> Iterator[Episode]:
        from ravla.data.hub import is_hub_id, snapshot

        taken: dict[str, int] = {}
        root = Path(self.options.path)
        if not root.exists() and is_hub_id(self.options.path):  # fetched through the Hub cache
            root = snapshot(self.options.path, "dataset", what="a LeRobot dataset")
        for ep in read_lerobot(root):
            if ep.meta.task not in tasks or (per_task and taken.get(ep.meta.task, 0) >= per_task):
                continue
            taken[ep.meta.task] = taken.get(ep.meta.task, 0) + 1
            self._stats.setdefault(ep.meta.task, {"kept": 0, "discarded": 0})["kept"] += 1
            ep.meta.split = split
            yield ep

    def stats(self) -> dict[str, dict[str, int]]:
        return self._stats
