"""The zarr backend: the embedded default, a directory per spec under ``stores/``.

    stores/<name>/
      manifest.json          layout, ravla version, normalisation statistics
      .writer.lock           the exclusive writer lock (flock)
      episodes.zarr/         data/<key> (all episodes along time), meta/episode_ends, meta/episode_info
      buffers/<buf>.zarr/    a context buffer: keys, features, states, chunks, mask, episode, t, task, sha256
      <stage>/               each stage's files and its manifest.json

Chunking and compression (measured with ``ravla bench store``, docs/benchmarks/store.md): images
one frame per chunk, zstd, which gave the fastest random reads of segment frames (16-frame chunks
append 3x faster but read slower; DESIGN.md §11: zarr sharding read through ``oindex`` was 8x
slower); low-dimensional arrays in chunks of ``lowdim_chunk`` rows, zstd.
"""

from __future__ import annotations

import json
import shutil
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zarr
from pydantic import Field
from zarr.codecs import BloscCodec, ZstdCodec

from ravla.data.episode import IMAGE_PREFIX, Episode, EpisodeMeta, check_episode, episode_hash
from ravla.errors import RavlaError
from ravla.registry import Options
from ravla.store.base import BufferData, EpisodeStore, Store, buffer_problems
from ravla.store.lock import WriterLock
from ravla.store.manifest import check_manifest, new_manifest, read_json, write_json


class ZarrEpisodes(EpisodeStore):
    def __init__(self, path: Path, options: Any, lock: WriterLock, on_write: Any = None):
        self.path = path
        self.options = options
        self._on_write = on_write  # called before the first write (the store writes its manifest)
        self._lock = lock
        self._root: zarr.Group | None = None
        self._ends: np.ndarray | None = None
        self._meta_cache: dict[int, EpisodeMeta] = {}

    # -- opening -----------------------------------------------------------------------------

    def _group(self, create: bool = False) -> zarr.Group | None:
        if self._root is None:
            if (self.path / "zarr.json").is_file():
                try:
                    self._root = zarr.open_group(self.path, mode="r+")
                except Exception as exc:
                    raise RavlaError(f"unreadable episode store ({type(exc).__name__}: {exc})",
                                     where=str(self.path)) from None
            elif create:
                root = zarr.open_group(self.path, mode="w")
                root.create_group("data")
                meta = root.create_group("meta")
                meta.create_array("episode_ends", shape=(0,), dtype="int64", chunks=(4096,))
                meta.create_array("episode_info", shape=(0,), dtype=str, chunks=(1024,))
                self._root = root
        return self._root

    def refresh(self) -> None:
        """Re-read what other processes committed since this store was opened."""
        self._root, self._ends = None, None
        self._meta_cache.clear()

    # -- reading -----------------------------------------------------------------------------

    @property
    def episode_ends(self) -> np.ndarray:
        if self._ends is None:
            root = self._group()
            self._ends = np.zeros(0, np.int64) if root is None else _committed(root)
        return self._ends

    def __len__(self) -> int:
        return int(self.episode_ends.shape[0])

    def keys(self) -> list[str]:
        root = self._group()
        return [] if root is None else sorted(root["data"].array_keys())

    def meta(self, i: int) -> EpisodeMeta:
        if not 0 <= i < len(self):
            raise IndexError(f"episode {i} out of range ({len(self)} episodes)")
        if i not in self._meta_cache:
            if not self._meta_cache:  # first access: read every committed entry at once
                infos = self._group()["meta/episode_info"][: len(self)]
                for j, s in enumerate(infos):
                    self._meta_cache[j] = EpisodeMeta.load(json.loads(str(s)))
            else:
                self._meta_cache[i] = EpisodeMeta.load(json.loads(str(self._group()["meta/episode_info"][i])))
        return self._meta_cache[i]

    def read(self, key: str, frames: np.ndarray) -> np.ndarray:
        root = self._group()
        if root is None or key not in root["data"]:
            raise RavlaError(f"no array '{key}' in the episode store (keys: {', '.join(self.keys())})",
                             where=str(self.path))
        frames = np.asarray(frames, dtype=np.int64)
        n = int(self.episode_ends[-1]) if len(self) else 0
        if frames.size and (frames.min() < 0 or frames.max() >= n):
            raise IndexError(f"frame index out of range [0, {n})")
        # zarr reads each chunk once for sorted unique indices; put repeats and order back after
        uniq, inverse = np.unique(frames, return_inverse=True)
        try:
            rows = root["data"][key].oindex[uniq]
        except Exception as exc:
            raise RavlaError(f"corrupted data in '{key}' ({type(exc).__name__}: {exc})",
                             where=str(self.path / "data" / key)) from None
        return rows[inverse]

    def stored_hash(self, i: int) -> str:
        return episode_hash(self.get(i).data)

    # -- writing -----------------------------------------------------------------------------

    def append(self, episode: Episode) -> int:
        where = f"{self.path} (episode {len(self)}, task {episode.meta.task})"
        check_episode(episode, where=where)
        with self._lock.hold():
            self.refresh()  # another writer may have committed since we opened
            if self._on_write:
                self._on_write()
            root = self._group(create=True)
            data = root["data"]
            n = len(self)
            start = int(self.episode_ends[-1]) if n else 0
            T = len(episode)
            if n and sorted(data.array_keys()) != sorted(episode.data):
                raise RavlaError(
                    f"episode keys {sorted(episode.data)} differ from the store's {sorted(data.array_keys())}",
                    where=where,
                )
            for key, value in episode.data.items():
                arr = data[key] if key in data else self._create(data, key, value)
                if arr.shape[1:] != value.shape[1:] or arr.dtype != value.dtype:
                    raise RavlaError(
                        f"'{key}' is {value.dtype} {value.shape[1:]} per step; the store holds "
                        f"{arr.dtype} {arr.shape[1:]}", where=where,
                    )
                # rows past the last committed episode are a crashed append's leftovers: overwrite
                arr.resize((start + T, *arr.shape[1:]))
                arr[start:start + T] = value
            meta = EpisodeMeta(**{**episode.meta.dump(), "sha256": episode_hash(episode.data)})
            info = root["meta/episode_info"]
            info.resize((n + 1,))
            info[n] = json.dumps(meta.dump(), default=str)
            ends = root["meta/episode_ends"]
            ends.resize((n + 1,))
            ends[n] = start + T  # the commit: only now is the episode visible
            self._ends = np.concatenate([self.episode_ends, [start + T]]).astype(np.int64)
            self._meta_cache[n] = meta
            return n

    def _create(self, data: zarr.Group, key: str, value: np.ndarray) -> zarr.Array:
        if key.startswith(IMAGE_PREFIX):
            chunks = (self.options.image_chunk, *value.shape[1:])
            codec = (BloscCodec(cname="lz4", clevel=5, shuffle="shuffle") if self.options.image_codec == "lz4"
                     else ZstdCodec(level=3))
        else:
            chunks = (self.options.lowdim_chunk, *value.shape[1:])
            codec = ZstdCodec(level=3)
        return data.create_array(key, shape=(0, *value.shape[1:]), dtype=value.dtype, chunks=chunks,
                                 compressors=codec)


def _committed(root: zarr.Group) -> np.ndarray:
    """The committed prefix of ``meta/episode_ends``.

    Growing the array and writing its new entry are two writes; a crash between them leaves a
    trailing fill value (0), which is not past the previous end. Such an entry, and anything
    the data arrays or the metadata do not cover, is an append that never committed.
    """
    ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    prev = np.concatenate([[0], ends[:-1]])
    bad = np.flatnonzero(ends <= prev)
    n = int(bad[0]) if bad.size else len(ends)
    n = min(n, root["meta/episode_info"].shape[0])
    rows = min((a.shape[0] for _, a in root["data"].arrays()), default=0)
    while n and ends[n - 1] > rows:
        n -= 1
    return ends[:n]


class ZarrStore(Store):
    class Options(Options):
        root: str = "stores"  # parent directory; the store is <root>/<spec name>
        lowdim_chunk: int = Field(512, ge=1)  # rows per chunk of actions/states
        image_chunk: int = Field(1, ge=1)  # frames per image chunk; 1 read fastest (ravla bench store)
        image_codec: Literal["lz4", "zstd"] = "zstd"  # zstd read faster and packed 2x smaller (ravla bench store)

    def __init__(self, options: "ZarrStore.Options", *, name: str | None = None, path: str | Path | None = None,
                 create: bool = True):
        if path is None:
            if name is None:
                raise ValueError("ZarrStore needs a spec name or a path")
            path = Path(options.root) / name
        self.options = options
        self.path = Path(path)
        self._lock = WriterLock(self.path / ".writer.lock")
        if (self.path / "manifest.json").is_file():
            check_manifest(self._manifest_raw(), str(self.path))
        elif not create:
            raise RavlaError("no ravla store here (no manifest.json)", where=str(self.path))
        self.episodes = ZarrEpisodes(self.path / "episodes.zarr", options, self._lock,
                                     self._ensure_manifest)

    def _manifest_raw(self) -> dict[str, Any]:
        return read_json(self.path / "manifest.json")

    def writer(self, *, wait: bool = False, timeout: float | None = None) -> AbstractContextManager[None]:
        return self._lock.hold(wait=wait, timeout=timeout)

    def manifest(self) -> dict[str, Any]:
        p = self.path / "manifest.json"
        return self._manifest_raw() if p.is_file() else new_manifest("zarr")

    def update_manifest(self, **entries: Any) -> None:
        with self._lock.hold():
            m = self.manifest()
            m.update(entries)
            write_json(self.path / "manifest.json", m)

    def _ensure_manifest(self) -> None:
        if not (self.path / "manifest.json").is_file():
            write_json(self.path / "manifest.json", new_manifest("zarr"))

    # -- buffers -----------------------------------------------------------------------------

    def _buffer_path(self, name: str) -> Path:
        return self.path / "buffers" / f"{name}.zarr"

    def buffers(self) -> list[str]:
        d = self.path / "buffers"
        return sorted(p.name[: -len(".zarr")] for p in d.glob("*.zarr")) if d.is_dir() else []

    def write_buffer(self, name: str, data: BufferData) -> None:
        with self._lock.hold():
            self._ensure_manifest()
            final = self._buffer_path(name)
            tmp = final.with_name(f".{name}.zarr.tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            g = zarr.open_group(tmp, mode="w")
            for field in BufferData.ARRAYS:
                a = np.asarray(getattr(data, field))
                if field == "task":
                    arr = g.create_array(field, shape=a.shape, dtype=str, chunks=(max(1, min(len(a), 4096)),))
                    if len(a):
                        arr[:] = a.astype(str)
                    continue
                chunks = (max(1, min(len(a), 256)), *a.shape[1:])
                arr = g.create_array(field, shape=a.shape, dtype=a.dtype, chunks=chunks,
                                     compressors=ZstdCodec(level=3))
                if len(a):
                    arr[:] = a
            hashes = data.segment_hashes()
            h = g.create_array("sha256", shape=hashes.shape, dtype=str, chunks=(max(1, min(len(hashes), 4096)),))
            if len(hashes):
                h[:] = hashes.astype(str)
            g.attrs.update({"attrs": data.attrs, "n": len(data)})
            # swap in whole: a reader sees the old buffer or the new one
            old = final.with_name(f".{name}.zarr.old")
            shutil.rmtree(old, ignore_errors=True)
            if final.exists():
                final.rename(old)
            tmp.rename(final)
            shutil.rmtree(old, ignore_errors=True)

    def _read_buffer_raw(self, name: str) -> tuple[BufferData, np.ndarray]:
        p = self._buffer_path(name)
        if not p.is_dir():
            raise RavlaError(f"no buffer '{name}'; buffers: {', '.join(self.buffers()) or 'none'}",
                             where=str(self.path))
        try:
            g = zarr.open_group(p, mode="r")
            arrays = {f: g[f][:] for f in BufferData.ARRAYS}
            arrays["task"] = np.asarray(arrays["task"]).astype(object)
            stored = np.asarray(g["sha256"][:]).astype(object)
            attrs = dict(g.attrs.get("attrs", {}))
        except RavlaError:
            raise
        except Exception as exc:
            raise RavlaError(f"unreadable buffer '{name}' ({type(exc).__name__}: {exc})", where=str(p)) from None
        return BufferData(**arrays, attrs=attrs), stored

    def read_buffer(self, name: str, *, verify: bool = True) -> BufferData:
        data, stored = self._read_buffer_raw(name)
        if verify:
            problems = buffer_problems(name, data, stored)
            if problems:
                more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                raise RavlaError(f"{problems[0]}{more}; run `ravla buffer verify`", where=str(self._buffer_path(name)))
        return data

    def buffer_problems(self, name: str) -> list[str]:
        try:
            data, stored = self._read_buffer_raw(name)
        except RavlaError as exc:
            return [str(exc)]
        return buffer_problems(name, data, stored)

    def stage_dir(self, stage: str) -> Path:
        d = self.path / stage
        d.mkdir(parents=True, exist_ok=True)
        return d
