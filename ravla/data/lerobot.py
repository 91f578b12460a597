"""LeRobotDataset v3 (image mode) read and written with pyarrow; no lerobot dependency.

    meta/info.json                              codebase_version v3.0, fps, features, paths
    meta/tasks.parquet                          task (pandas index) → task_index
    meta/episodes/chunk-000/file-000.parquet    one row per episode: index, tasks, length, from/to
    data/chunk-000/file-000.parquet             one row per frame; images as PNG bytes (lossless)

ravla's own per-episode metadata (task id, split, success, seed) rides in ``ravla/*`` columns of
the episodes table, which LeRobot ignores; a dataset without them gets task ids from its
instructions.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from ravla.data.episode import IMAGE_PREFIX, Episode, EpisodeMeta, check_episode
from ravla.errors import RavlaError
from ravla.registry import Options

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
LE_IMAGE = "observation.images."


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:80] or "task"


def _pandas_meta(index: str, columns: list[tuple[str, str, str]]) -> bytes:
    """Pandas metadata making ``index`` the DataFrame index, as ``DataFrame.to_parquet`` writes it."""
    cols = [{"name": n, "field_name": n, "pandas_type": pt, "numpy_type": nt, "metadata": None} for n, pt, nt in columns]
    return json.dumps({
        "index_columns": [index], "column_indexes": [], "columns": cols,
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3",
    }).encode()


def write_lerobot(episodes: list[Episode], dest: Path, *, fps: float = 10.0, robot_type: str = "unknown",
                  state_names: list[str] | None = None, action_names: list[str] | None = None) -> int:
    """Write episodes as a LeRobot v3 dataset at ``dest`` (must not exist or be empty)."""
    dest = Path(dest)
    if dest.exists() and any(dest.iterdir()):
        raise RavlaError("destination exists and is not empty", where=str(dest))
    if not episodes:
        raise RavlaError("no episodes to export")
    first = episodes[0]
    cams = first.cameras
    tasks: dict[str, int] = {}
    cols: dict[str, list[Any]] = {k: [] for k in ("observation.state", "action", "timestamp", "frame_index",
                                                   "episode_index", "index", "task_index")}
    for c in cams:
        cols[LE_IMAGE + c] = []
    ep_rows: dict[str, list[Any]] = {k: [] for k in (
        "episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
        "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index",
        "ravla/task", "ravla/split", "ravla/success", "ravla/seed", "ravla/source")}
    index = 0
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
        for c in cams:
            cols[LE_IMAGE + c].extend({"bytes": _png(f), "path": None} for f in ep.image(c))
        for k, v in (("episode_index", e), ("tasks", [ep.meta.instruction]), ("length", T),
                     ("data/chunk_index", 0), ("data/file_index", 0), ("dataset_from_index", index),
                     ("dataset_to_index", index + T), ("meta/episodes/chunk_index", 0),
                     ("meta/episodes/file_index", 0), ("ravla/task", ep.meta.task), ("ravla/split", ep.meta.split),
                     ("ravla/success", bool(ep.meta.success)), ("ravla/seed", ep.meta.seed),
                     ("ravla/source", ep.meta.source)):
            ep_rows[k].append(v)
        index += T
    S, A = first.data["state"].shape[1], first.data["action"].shape[1]
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    fields = [
        pa.field("observation.state", pa.list_(pa.float32(), S)), pa.field("action", pa.list_(pa.float32(), A)),
        pa.field("timestamp", pa.float32()), pa.field("frame_index", pa.int64()),
        pa.field("episode_index", pa.int64()), pa.field("index", pa.int64()), pa.field("task_index", pa.int64()),
    ] + [pa.field(LE_IMAGE + c, image_type) for c in cams]
    table = pa.table({f.name: pa.array(cols[f.name], type=f.type) for f in fields}, schema=pa.schema(fields))
    (dest / "data/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(table, dest / DATA_PATH.format(chunk_index=0, file_index=0))
    (dest / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(ep_rows), dest / EPISODES_PATH)
    names = list(tasks)
    task_table = pa.table({"task_index": pa.array([tasks[n] for n in names], pa.int64()),
                           "task": pa.array(names, pa.string())})
    task_table = task_table.replace_schema_metadata(
        {b"pandas": _pandas_meta("task", [("task_index", "int64", "int64"), ("task", "unicode", "object")])})
    pq.write_table(task_table, dest / "meta/tasks.parquet")
    H, W = first.image(cams[0]).shape[1:3] if cams else (0, 0)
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
        features[LE_IMAGE + c] = {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]}
    info = {
        "codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": len(episodes),
        "total_frames": index, "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH, "video_path": None, "features": features,
    }
    (dest / "meta/info.json").write_text(json.dumps(info, indent=2))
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


def read_lerobot(root: Path) -> Iterator[Episode]:
    """Episodes of a LeRobot v3 dataset in image mode; a missing key, a ragged or inconsistent episode,
    shapes that disagree with ``info.json`` or an episode index with gaps or repeats are an error."""
    root = Path(root)
    info_path = root / "meta/info.json"
    if not info_path.is_file():
        raise RavlaError("not a LeRobot v3 dataset (no meta/info.json)", where=str(root))
    info = _read_json(info_path)
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise RavlaError(f"LeRobot dataset version {info.get('codebase_version')!r}; ravla reads v3.x",
                         where=str(info_path))
    features = info.get("features", {})
    if not isinstance(features, dict):
        raise RavlaError("'features' is not a map", where=str(info_path))
    for key in ("observation.state", "action"):
        if key not in features:
            raise RavlaError(f"missing feature '{key}'", where=str(info_path))
    cams = [k[len(LE_IMAGE):] for k, f in features.items() if k.startswith(LE_IMAGE)]
    video = [k for k in cams if features[LE_IMAGE + k].get("dtype") == "video"]
    if video:
        raise RavlaError(f"camera(s) {', '.join(video)} are stored as video; ravla imports image mode only",
                         where=str(info_path))
    shapes = {"state": _feature_shape(features, "observation.state", str(info_path)),
              "action": _feature_shape(features, "action", str(info_path))}
    for c in cams:
        shapes[IMAGE_PREFIX + c] = _feature_shape(features, LE_IMAGE + c, str(info_path))
    ep_path = root / EPISODES_PATH
    if not ep_path.is_file():
        raise RavlaError("missing episodes table", where=str(ep_path))
    eps = _read_parquet(ep_path).to_pylist()
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not data_files:
        raise RavlaError("no data parquet files", where=str(root / "data"))
    tables = [_read_parquet(p) for p in data_files]
    try:
        table = pa.concat_tables(tables)
    except pa.ArrowException as exc:
        raise RavlaError(f"data files disagree in their columns ({exc})", where=str(root / "data")) from None
    need = ["observation.state", "action", "episode_index"] + [LE_IMAGE + c for c in cams]
    for key in need:
        if key not in table.column_names:
            raise RavlaError(f"data table has no column '{key}'", where=str(data_files[0]))
    _check_episode_index(eps, table, info, ep_path)
    ep_index = np.asarray(table.column("episode_index").to_numpy())
    frame_index = (np.asarray(table.column("frame_index").to_numpy()) if "frame_index" in table.column_names
                   else None)
    for row in eps:
        e = int(row["episode_index"])
        sel = np.flatnonzero(ep_index == e)
        where = f"{root} (episode {e})"
        if len(sel) != int(row["length"]):
            raise RavlaError(f"episodes table says {row['length']} frames, data has {len(sel)}", where=where)
        if len(sel) and sel[-1] - sel[0] + 1 != len(sel):
            raise RavlaError("its frames are not contiguous in the data table (rows of other episodes between)",
                             where=where)
        if frame_index is not None and not np.array_equal(frame_index[sel], np.arange(len(sel))):
            raise RavlaError("frame_index does not count 0, 1, 2, ... (frames missing, repeated or out of order)",
                             where=where)
        part = table.take(pa.array(sel))
        try:
            data = {
                "state": np.asarray(part.column("observation.state").to_pylist(), dtype=np.float32),
                "action": np.asarray(part.column("action").to_pylist(), dtype=np.float32),
            }
        except (ValueError, TypeError) as exc:  # ragged lists
            raise RavlaError(f"state or action rows of different lengths ({exc})", where=where) from None
        for c in cams:
            frames = [_decode_png(x, f"{where}, camera {c}, frame {t}")
                      for t, x in enumerate(part.column(LE_IMAGE + c).to_pylist())]
            data[IMAGE_PREFIX + c] = np.stack(frames).astype(np.uint8) if frames else np.zeros((0, 0, 0, 3), np.uint8)
        for key, want in shapes.items():
            got = tuple(data[key].shape[1:])
            if got != want:
                raise RavlaError(f"'{key}' is {got} per step, meta/info.json says {want}", where=where)
        instruction = (row.get("tasks") or [""])[0]
        meta = EpisodeMeta(
            task=row.get("ravla/task") or _slug(instruction), instruction=instruction,
            source=row.get("ravla/source") or "lerobot", split=row.get("ravla/split") or "train",
            success=bool(row["ravla/success"]) if row.get("ravla/success") is not None else True,
            seed=row.get("ravla/seed"), extra={"lerobot_episode": e},
        )
        ep = Episode(data, meta)
        check_episode(ep, where=where)
        yield ep
    if "total_frames" in info and info["total_frames"] != table.num_rows:
        raise RavlaError(f"meta/info.json says total_frames {info['total_frames']}, the data holds {table.num_rows}",
                         where=str(info_path))


def _check_episode_index(eps: list[dict[str, Any]], table: pa.Table, info: dict[str, Any], where: Path) -> None:
    """Episode indices 0..N-1, each once, in the episodes table and the data; totals as info.json says."""
    index = [row.get("episode_index") for row in eps]
    if any(not isinstance(i, int) for i in index):
        raise RavlaError("an episode row has no integer episode_index", where=str(where))
    seen: set[int] = set()
    for i in index:
        if i in seen:
            raise RavlaError(f"episode {i} appears twice in the episodes table", where=str(where))
        seen.add(i)
    missing = sorted(set(range(len(index))) - seen)
    if missing:
        raise RavlaError(f"the episode index has a gap: episode {missing[0]} is missing "
                         f"({len(index)} rows, indices {min(index)}..{max(index)})", where=str(where))
    in_data = set(np.unique(np.asarray(table.column("episode_index").to_numpy())).tolist())
    stray = sorted(in_data - seen)
    if stray:
        raise RavlaError(f"the data has frames of episode {stray[0]}, which the episodes table does not list",
                         where=str(where))
    for key, got in (("total_episodes", len(index)),):
        if key in info and info[key] != got:
            raise RavlaError(f"meta/info.json says {key} {info[key]}, the dataset holds {got}",
                             where=str(where.parent.parent.parent / "info.json"))


class LeRobotSource:
    """``source: {kind: lerobot, path: DIR}``: episodes from a LeRobot v3 dataset (image mode)."""

    class Options(Options):
        path: str  # dataset root (with meta/info.json)

    def __init__(self, options: "LeRobotSource.Options", **_: Any):
        self.options = options
        self._stats: dict[str, dict[str, int]] = {}

    def episodes(self, tasks: list[str], *, split: str, per_task: int, seed_base: int) -> Iterator[Episode]:
        taken: dict[str, int] = {}
        for ep in read_lerobot(Path(self.options.path)):
            if ep.meta.task not in tasks or (per_task and taken.get(ep.meta.task, 0) >= per_task):
                continue
            taken[ep.meta.task] = taken.get(ep.meta.task, 0) + 1
            self._stats.setdefault(ep.meta.task, {"kept": 0, "discarded": 0})["kept"] += 1
            ep.meta.split = split
            yield ep

    def stats(self) -> dict[str, dict[str, int]]:
        return self._stats
