"""The zarr backend: the embedded default, a directory per spec under ``stores/``, or a prefix on an
object store (``root: s3://bucket/prefix``, any fsspec URL; ``ravla.store.location``).

    stores/<name>/
      manifest.json          layout, ravla version, normalisation statistics
      .writer.lock           the exclusive writer lock (flock); on an object store .writer.lease
      episodes.zarr/         data/<key> (all episodes along time), meta/episode_ends, meta/episode_info
      buffers/<buf>.zarr/    a context buffer: keys, features, states, chunks, mask, episode, t, task, sha256
      <stage>/               each stage's files and its manifest.json (on an object store: synced from a
                             local staging directory, ``ravla.store.staging``)

Chunking and compression (measured with ``ravla bench store``, docs/benchmarks/store.md): images
one frame per chunk, zstd, which gave the fastest random reads of segment frames (16-frame chunks
append 3x faster but read slower; measured here: zarr sharding read through ``oindex`` was 8x
slower); low-dimensional arrays in chunks of ``lowdim_chunk`` rows, zstd.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from collections.abc import Iterable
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
from ravla.store.base import BufferData, EpisodeStore, Store, attrs_hash, buffer_digest, buffer_problems
from ravla.store.location import Local, Remote, join, location
from ravla.store.lock import LeaseLock, WriterLock
from ravla.store.manifest import check_manifest, new_manifest, read_json, write_json
from ravla.store.staging import StageMirror, default_staging

Location = Local | Remote
log = logging.getLogger(__name__)


class ZarrEpisodes(EpisodeStore):
    def __init__(self, path: Location, options: Any, lock: WriterLock | LeaseLock, store: ZarrStore | None = None):
        self.path = path  # a Local or Remote location
        self.options = options
        self._store = store  # holds the manifest: the independent index and the commit point
        self._lock = lock
        self._root: zarr.Group | None = None
        self._ends: np.ndarray | None = None
        self._meta_cache: dict[int, EpisodeMeta] = {}
        self._raw_info: list[Any] | None = None

    # -- opening -----------------------------------------------------------------------------

    def _group(self, create: bool = False) -> zarr.Group | None:
        if self._root is None:
            if (self.path / "zarr.json").is_file():
                try:
                    self._root = zarr.open_group(self.path.zarr(), mode="r+")
                except Exception as exc:
                    raise RavlaError(
                        f"unreadable episode store ({type(exc).__name__}: {exc})", where=str(self.path)
                    ) from None
            elif create:
                root = zarr.open_group(self.path.zarr(), mode="w")
                root.create_group("data")
                meta = root.create_group("meta")
                meta.create_array("episode_ends", shape=(0,), dtype="int64", chunks=(4096,))
                meta.create_array("episode_info", shape=(0,), dtype=str, chunks=(1024,))
                self._root = root
        return self._root

    def refresh(self) -> None:
        """Re-read what other processes committed since this store was opened."""
        self._root, self._ends, self._raw_info = None, None, None
        self._meta_cache.clear()

    def _index(self) -> dict[str, Any] | None:
        return self._store.episode_index() if self._store is not None else None

    # -- reading -----------------------------------------------------------------------------

    @property
    def episode_ends(self) -> np.ndarray:
        """The committed ends, checked against the data and the manifest's index (a RavlaError if they disagree)."""
        if self._ends is None:
            index = self._index()
            root = self._group()
            if root is None:
                if index and int(index.get("count", 0)):
                    raise RavlaError(
                        f"manifest.json records {index['count']} episodes, but there is no episode store",
                        where=str(self.path),
                    )
                self._ends = np.zeros(0, np.int64)
            else:
                self._ends = _committed(root, index, self.path)
        return self._ends

    def __len__(self) -> int:
        return int(self.episode_ends.shape[0])

    def keys(self) -> list[str]:
        root = self._group()
        if root is None or not len(self):  # arrays no committed episode owns are a killed append's leftovers
            return []
        return sorted(root["data"].array_keys())

    def meta(self, i: int) -> EpisodeMeta:
        if not 0 <= i < len(self):
            raise IndexError(f"episode {i} out of range ({len(self)} episodes)")
        if i not in self._meta_cache:
            if self._raw_info is None:  # first access: read every committed entry at once
                info = _member(self._group(), "meta/episode_info", self.path)
                self._raw_info = list(_read_1d(info, "meta/episode_info", self.path, len(self)))
            self._meta_cache[i] = _load_meta(self._raw_info[i], i, self.path)
        return self._meta_cache[i]

    def read(self, key: str, frames: np.ndarray) -> np.ndarray:
        root = self._group()
        if root is None or key not in root["data"]:
            raise RavlaError(
                f"no array '{key}' in the episode store (keys: {', '.join(self.keys())})", where=str(self.path)
            )
        frames = np.asarray(frames, dtype=np.int64)
        n = int(self.episode_ends[-1]) if len(self) else 0
        if frames.size and (frames.min() < 0 or frames.max() >= n):
            raise IndexError(f"frame index out of range [0, {n})")
        # zarr reads each chunk once for sorted unique indices; put repeats and order back after
        uniq, inverse = np.unique(frames, return_inverse=True)
        try:
            rows = root["data"][key].oindex[uniq]
        except Exception as exc:
            raise RavlaError(
                f"corrupted data in '{key}' ({type(exc).__name__}: {exc})", where=str(self.path / "data" / key)
            ) from None
        return rows[inverse]

    def stored_hash(self, i: int) -> str:
        # contiguous slices: zarr decodes each chunk once, far faster than the point reads of ``read``
        if not 0 <= i < len(self):
            raise IndexError(f"episode {i} out of range ({len(self)} episodes)")
        a, b = self.episode_start(i), int(self.episode_ends[i])
        root = self._group()
        assert root is not None, "an episode in range means the episode store exists"
        data = root["data"]
        rows = {}
        for key in self.keys():
            try:
                rows[key] = data[key][a:b]
            except Exception as exc:
                raise RavlaError(
                    f"corrupted data in '{key}' ({type(exc).__name__}: {exc})", where=str(self.path / "data" / key)
                ) from None
        return episode_hash(rows)

    # -- writing -----------------------------------------------------------------------------

    def append(self, episode: Episode) -> int:
        return self.extend([episode])[0]

    def extend(self, episodes: Iterable[Episode]) -> list[int]:
        """Append episodes as one transaction: all of them become visible at once, or none.

        Each episode's rows, then its metadata, then its ``episode_ends`` entry are written past the
        last committed episode; the commit is the manifest's index (count, frames, hash of the
        ends), written last and atomically. A crash before it leaves rows and entries that readers
        ignore and the next writer overwrites; nothing a committed episode owns is touched. A
        store's first append commits an empty index before its first row, so that a crash in a new
        store leaves no episode visible either (without the index readers would count by
        ``episode_ends``, as for stores written before it existed).
        """
        with self._lock.hold():
            self.refresh()  # another writer may have committed since we opened
            committed = self.episode_ends  # a store whose index does not check out is refused here
            added: list[int] = []
            try:
                ends = [int(e) for e in committed]
                for episode in episodes:
                    n = len(ends)
                    where = f"{self.path} (episode {n}, task {episode.meta.task})"
                    check_episode(episode, where=where)
                    if self._store is not None:
                        self._store._ensure_manifest()
                        if not ends and self._index() is None:
                            # a store's first episode: commit the empty index before any row is written, so
                            # that readers count by it and never by episode_ends, which a kill leaves half-grown
                            self._commit(np.zeros(0, np.int64))
                    root = self._group(create=True)
                    start = ends[-1] if ends else 0
                    self._write_rows(root, episode, start, fresh=not ends, where=where)
                    self._write_meta(root, episode, n)
                    self._write_end(root, n, start + len(episode))
                    ends.append(start + len(episode))
                    added.append(n)
                if added:
                    self._commit(np.asarray(ends, dtype=np.int64))
            except OSError as exc:  # read-only, disk full: nothing was committed
                raise RavlaError(
                    f"cannot write the episode store ({exc.strerror or exc}); nothing of this append was committed",
                    where=str(self.path),
                ) from None
            finally:
                self.refresh()
            return added

    def _write_rows(self, root: zarr.Group, episode: Episode, start: int, *, fresh: bool, where: str) -> None:
        data = root["data"]
        stored = sorted(data.array_keys())
        if fresh:  # nothing committed: arrays left by a crashed first append hold nothing of value
            for key in stored:
                a, v = data[key], episode.data.get(key)
                if v is None or a.shape[1:] != v.shape[1:] or a.dtype != v.dtype:
                    del data[key]
        elif stored != sorted(episode.data):
            raise RavlaError(f"episode keys {sorted(episode.data)} differ from the store's {stored}", where=where)
        for key, value in episode.data.items():
            arr = data[key] if key in data else self._create(data, key, value)
            if arr.shape[1:] != value.shape[1:] or arr.dtype != value.dtype:
                raise RavlaError(
                    f"'{key}' is {value.dtype} {value.shape[1:]} per step; the store holds {arr.dtype} {arr.shape[1:]}",
                    where=where,
                )
            # rows past the last committed end are a crashed append's leftovers: overwrite them
            arr.resize((start + len(episode), *arr.shape[1:]))
            arr[start:] = value

    def _write_meta(self, root: zarr.Group, episode: Episode, n: int) -> None:
        meta = EpisodeMeta(**{**episode.meta.dump(), "sha256": episode_hash(episode.data)})
        info = root["meta/episode_info"]
        info.resize((n + 1,))
        info[n] = json.dumps(meta.dump(), default=str)

    def _write_end(self, root: zarr.Group, n: int, end: int) -> None:
        ends = root["meta/episode_ends"]
        ends.resize((n + 1,))
        ends[n] = end

    def _commit(self, ends: np.ndarray) -> None:
        """Only now are the new episodes visible (the store's manifest is replaced atomically)."""
        if self._store is not None:
            self._store._write_index(index_entry(ends))

    def _create(self, data: zarr.Group, key: str, value: np.ndarray) -> zarr.Array:
        if key.startswith(IMAGE_PREFIX):
            chunks = (self.options.image_chunk, *value.shape[1:])
            codec = (
                BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")
                if self.options.image_codec == "lz4"
                else ZstdCodec(level=3)
            )
        else:
            chunks = (self.options.lowdim_chunk, *value.shape[1:])
            codec = ZstdCodec(level=3)
        return data.create_array(key, shape=(0, *value.shape[1:]), dtype=value.dtype, chunks=chunks, compressors=codec)


def index_entry(ends: np.ndarray) -> dict[str, Any]:
    """The manifest's independent index of the committed episodes: count, frames, hash of the ends."""
    ends = np.ascontiguousarray(ends, dtype="<i8")
    return {
        "count": int(len(ends)),
        "frames": int(ends[-1]) if len(ends) else 0,
        "ends_sha256": hashlib.sha256(ends.tobytes()).hexdigest(),
    }


def _load_meta(raw: Any, i: int, path: Location) -> EpisodeMeta:
    try:
        return EpisodeMeta.load(json.loads(str(raw)))
    except (json.JSONDecodeError, TypeError) as exc:
        raise RavlaError(
            f"meta/episode_info entry {i} is corrupted ({type(exc).__name__}); run `ravla buffer verify`",
            where=str(path),
        ) from None


def _committed(root: zarr.Group, index: dict[str, Any] | None, path: Location) -> np.ndarray:
    """The committed prefix of ``meta/episode_ends``, checked; a RavlaError names any disagreement.

    With the manifest's index (every store written by this version) the committed episodes are the
    index's ``count``; entries past it are a crashed append's leftovers. The committed ends must
    match the index's frames and hash, rise strictly, have their metadata, and lie within every
    data array. A store without the index (written before it existed) commits by ``episode_ends``
    alone: only a trailing fill value (0, an entry grown but never written) is a leftover there.
    Never is a disagreement read as leftovers: that would hide a committed episode and let the next
    append overwrite its frames.
    """
    where = str(path)
    # each read on its own, so that an error names the file that is damaged, not the index as a whole
    ends_all = np.asarray(_read_1d(_member(root, "meta/episode_ends", path), "meta/episode_ends", path), dtype=np.int64)
    n_info = int(_member(root, "meta/episode_info", path).shape[0])
    data = _member(root, "data", path)
    rows = {k: int(_member(data, k, path / "data").shape[0]) for k in (path / "data").dirs("")}
    if index is not None:
        n = int(index.get("count", -1))
        if not 0 <= n <= len(ends_all):
            raise RavlaError(
                f"manifest.json records {index.get('count')} episodes but meta/episode_ends has "
                f"{len(ends_all)} entries; the index is corrupted",
                where=where,
            )
    else:
        n = len(ends_all)
        if n and ends_all[-1] <= (ends_all[-2] if n > 1 else 0):
            n -= 1  # grown, never written: a torn commit
    ends = ends_all[:n]
    prev = np.concatenate([[0], ends[:-1]])
    bad = np.flatnonzero(ends <= prev)
    if bad.size:
        i = int(bad[0])
        raise RavlaError(
            f"meta/episode_ends entry {i} is {int(ends[i])}, not after the previous end "
            f"{int(prev[i])}; the episode index is corrupted (run `ravla buffer verify`)",
            where=where,
        )
    if n_info < n:
        raise RavlaError(
            f"meta/episode_info has {n_info} entries for {n} committed episodes; the index is corrupted", where=where
        )
    frames = int(ends[-1]) if n else 0
    for key, r in sorted(rows.items()):
        if r < frames:
            i = int(np.searchsorted(ends, r, side="right"))
            raise RavlaError(
                f"data/{key} holds {r} rows, but meta/episode_ends says episode {i} ends at "
                f"{int(ends[i])}; the index covers more rows than the data",
                where=where,
            )
    if index is not None:
        want = index_entry(ends)
        if int(index.get("frames", -1)) != frames or index.get("ends_sha256") != want["ends_sha256"]:
            bad_i = _first_past(ends, index)
            raise RavlaError(
                f"meta/episode_ends does not match manifest.json's index ({index.get('count')} "
                f"episodes, {index.get('frames')} frames){bad_i}; the index is corrupted "
                "(run `ravla buffer verify`)",
                where=where,
            )
    return ends


def _member(group: zarr.Group, name: str, path: Location) -> Any:
    """``group[name]``, an array or group of the episode store; a RavlaError names its metadata file
    (``name/zarr.json``) if that is missing or unreadable."""
    try:
        return group[name]
    except Exception as exc:
        meta = path / name / "zarr.json"
        what = "missing" if not meta.is_file() else f"unreadable ({type(exc).__name__}: {exc})"
        raise RavlaError(f"{what}; the episode store is damaged (run `ravla buffer verify`)", where=str(meta)) from None


def _read_1d(arr: zarr.Array, name: str, path: Location, stop: int | None = None) -> np.ndarray:
    """``arr[:stop]`` of a 1-D index array (episode_ends, episode_info); a chunk that does not decode
    (truncated, bit-flipped) is a RavlaError naming that chunk's file."""
    try:
        return arr[:stop]
    except Exception as exc:
        chunk = _bad_chunk(arr, stop)
        raise RavlaError(
            f"unreadable chunk of {name} ({type(exc).__name__}: {exc}); the episode store is damaged "
            "(run `ravla buffer verify`)",
            where=str(path / name / chunk if chunk else path / name),
        ) from None


def _bad_chunk(arr: zarr.Array, stop: int | None) -> str | None:
    """The key (``c/<i>``) of the first chunk of a 1-D array that fails to read, if one does alone."""
    size, n = int(arr.chunks[0]), int(arr.shape[0] if stop is None else min(stop, arr.shape[0]))
    for i in range(-(-n // size)):
        try:
            arr[i * size : min(n, (i + 1) * size)]
        except Exception:
            return str(arr.metadata.encode_chunk_key((i,)))
    return None


def _first_past(ends: np.ndarray, index: dict[str, Any]) -> str:
    frames = index.get("frames")
    if isinstance(frames, int) and len(ends) and int(ends[-1]) != frames:
        return f": the last end is {int(ends[-1])}, the manifest says {frames}"
    return ""


class ZarrStore(Store):
    class Options(Options):
        root: str = "stores"  # parent directory or fsspec URL (s3://bucket/prefix); the store is <root>/<spec name>
        storage_options: dict[str, Any] = {}  # passed to fsspec for a URL root (endpoint_url, key, secret, …)
        lease_seconds: float = Field(60.0, gt=0)  # object stores: a writer's lease lapses this long unrenewed
        staging: str | None = None  # object stores: local copy of stage outputs (default ~/.cache/ravla/stage/…)
        lowdim_chunk: int = Field(512, ge=1)  # rows per chunk of actions/states
        image_chunk: int = Field(1, ge=1)  # frames per image chunk; 1 read fastest (ravla bench store)
        image_codec: Literal["lz4", "zstd"] = "zstd"  # zstd read faster and packed 2x smaller (ravla bench store)

    def __init__(
        self,
        options: ZarrStore.Options,
        *,
        name: str | None = None,
        path: str | Path | None = None,
        create: bool = True,
    ):
        if path is None:
            if name is None:
                raise ValueError("ZarrStore needs a spec name or a path")
            path = join(options.root, name)
        self.options = options
        self.loc: Location = location(path, {"use_listings_cache": False, **options.storage_options})
        self.url = str(self.loc)  # the store's directory or URL, for messages
        self.path: Path | None = None if self.loc.remote else self.loc.path  # None on an object store
        if self.path is not None and self.path.exists() and not self.path.is_dir():
            raise RavlaError("a store is a directory (stores/<name>); this is a file", where=str(self.path))
        if self.loc.remote:
            self._lock: WriterLock | LeaseLock = LeaseLock(self.loc / ".writer.lease", self.url, options.lease_seconds)
            self._mirror = StageMirror(
                self.loc, Path(options.staging) if options.staging else default_staging(self.url)
            )
        else:
            self._lock = WriterLock(self.loc.path / ".writer.lock")
        self._pulled: dict[str, tuple[bool, str | None]] = {}  # stage -> (pulled by the writer, manifest ETag)
        if (self.loc / "manifest.json").is_file():
            check_manifest(self._manifest_raw(), self.url)
        elif not create:
            raise RavlaError("no ravla store here (no manifest.json)", where=self.url)
        self.episodes = ZarrEpisodes(self.loc / "episodes.zarr", options, self._lock, self)

    def __reduce__(self) -> tuple[Any, ...]:
        # a store crosses into worker processes by where it is, and opens there again
        return _reopen, (type(self), self.options, self.url)

    def _manifest_raw(self) -> dict[str, Any]:
        return read_json(self.loc / "manifest.json")

    def writer(self, *, wait: bool = False, timeout: float | None = None) -> AbstractContextManager[None]:
        return self._lock.hold(wait=wait, timeout=timeout)

    def manifest(self) -> dict[str, Any]:
        p = self.loc / "manifest.json"
        return self._manifest_raw() if p.is_file() else new_manifest("zarr")

    def update_manifest(self, **entries: Any) -> None:
        if "episodes" in entries:
            raise ValueError("the manifest's 'episodes' index is written by the episode store alone")
        with self._lock.hold():
            m = self.manifest()
            m.update(entries)
            self._lock.check()
            write_json(self.loc / "manifest.json", m)

    def _ensure_manifest(self) -> None:
        if not (self.loc / "manifest.json").is_file():
            write_json(self.loc / "manifest.json", new_manifest("zarr"))

    def episode_index(self) -> dict[str, Any] | None:
        """The manifest's index of committed episodes (None for a store written before it existed)."""
        if not (self.loc / "manifest.json").is_file():
            return None
        index = self._manifest_raw().get("episodes")
        if index is not None and not isinstance(index, dict):
            raise RavlaError("manifest.json 'episodes' is not an index (count, frames, ends_sha256)", where=self.url)
        return index

    def _write_index(self, entry: dict[str, Any]) -> None:
        with self._lock.hold():
            m = self.manifest()
            m["episodes"] = entry
            self._lock.check()  # on an object store: the lease is still ours, so this commit is the writer's
            write_json(self.loc / "manifest.json", m)

    # -- buffers -----------------------------------------------------------------------------

    def _buffer_path(self, name: str) -> Location:
        return self.loc / "buffers" / f"{name}.zarr"

    def buffers(self) -> list[str]:
        return [n[: -len(".zarr")] for n in (self.loc / "buffers").dirs(".zarr")]

    def write_buffer(self, name: str, data: BufferData) -> None:
        with self._lock.hold():
            self._ensure_manifest()
            final = self._buffer_path(name)
            if isinstance(final, Remote):
                # no rename on an object store: the old buffer goes, the new one is written in place and
                # its group attrs (n, attrs hash) are put last: until then a reader finds it incomplete
                final.rmtree()
                g = zarr.open_group(final.zarr(), mode="w")
                _fill_buffer(g, data)
                self._lock.check()
                g.attrs.update(_buffer_attrs(data))
                return
            final_p = final.path
            tmp = final_p.with_name(f".{name}.zarr.tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            g = zarr.open_group(tmp, mode="w")
            _fill_buffer(g, data)
            g.attrs.update(_buffer_attrs(data))
            # swap in whole: a reader sees the old buffer or the new one
            old = final_p.with_name(f".{name}.zarr.old")
            shutil.rmtree(old, ignore_errors=True)
            if final_p.exists():
                final_p.rename(old)
            tmp.rename(final_p)
            shutil.rmtree(old, ignore_errors=True)

    def _read_buffer_raw(self, name: str) -> tuple[BufferData, np.ndarray, str | None]:
        p = self._buffer_path(name)
        if not p.is_dir():
            raise RavlaError(f"no buffer '{name}'; buffers: {', '.join(self.buffers()) or 'none'}", where=self.url)
        try:
            g = zarr.open_group(p.zarr(), mode="r")
            if "n" not in g.attrs:
                raise RavlaError(
                    f"buffer '{name}' is incomplete (its write did not finish); run the stage "
                    "that writes it again (ravla compose)",
                    where=str(p),
                )
            arrays = {f: g[f][:] for f in BufferData.ARRAYS}
            arrays["task"] = np.asarray(arrays["task"]).astype(object)
            stored = np.asarray(g["sha256"][:]).astype(object)
            attrs = dict(g.attrs.get("attrs", {}))
            attrs_sha = g.attrs.get("attrs_sha256")
        except RavlaError:
            raise
        except Exception as exc:
            raise RavlaError(f"unreadable buffer '{name}' ({type(exc).__name__}: {exc})", where=str(p)) from None
        return BufferData(**arrays, attrs=attrs), stored, attrs_sha

    def read_buffer(self, name: str, *, verify: bool = True) -> BufferData:
        data, stored, attrs_sha = self._read_buffer_raw(name)
        if verify:
            problems = buffer_problems(name, data, stored, attrs_sha)
            if problems:
                more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                raise RavlaError(f"{problems[0]}{more}; run `ravla buffer verify`", where=str(self._buffer_path(name)))
        return data

    def buffer_problems(self, name: str) -> list[str]:
        try:
            data, stored, attrs_sha = self._read_buffer_raw(name)
        except RavlaError as exc:
            return [str(exc)]
        return buffer_problems(name, data, stored, attrs_sha)

    def buffer_digest(self, name: str) -> str:
        p = self._buffer_path(name)
        if not p.is_dir():
            raise RavlaError(f"no buffer '{name}'; buffers: {', '.join(self.buffers()) or 'none'}", where=self.url)
        try:  # the stored hashes only: read_buffer checks them against the content
            g = zarr.open_group(p.zarr(), mode="r")
            stored, attrs_sha = np.asarray(g["sha256"][:]).astype(object), g.attrs.get("attrs_sha256")
        except Exception as exc:
            raise RavlaError(f"unreadable buffer '{name}' ({type(exc).__name__}: {exc})", where=str(p)) from None
        return buffer_digest(stored, attrs_sha)

    def stage_root(self) -> Path:
        return self._mirror.local if self.loc.remote else self.loc.path

    # -- stage outputs -----------------------------------------------------------------------

    def stage_dir(self, stage: str) -> Path:
        """The stage's directory; on an object store a local copy, pulled on first use and again when the
        stage's remote manifest changed (another process finished it); ``publish_stage`` puts it back.
        The writer's first use prunes local files the object store does not have."""
        if not self.loc.remote:
            d = self.loc.path / stage
            d.mkdir(parents=True, exist_ok=True)
            return d
        writer = self._lock.held()
        try:
            last = self._pulled.get(stage)  # (pulled by the writer, the manifest's ETag then)
            if writer and last is not None and last[0]:
                return self._mirror.local / stage  # the writer's copy is what it is writing
            tag = self._mirror.manifest_tag(stage)
            if last is None or writer or tag != last[1]:  # first use, or another process finished the stage
                self._mirror.pull(stage, prune=writer)
            self._pulled[stage] = (writer, tag)
        except OSError as exc:
            raise RavlaError(
                f"cannot copy stage '{stage}' from the object store ({type(exc).__name__}: {exc})",
                where=f"{self.url}/{stage}",
            ) from None
        return self._mirror.local / stage

    def publish_stage(self, stage: str) -> None:
        if not self.loc.remote:
            return
        with self._lock.hold():
            self._lock.check()
            try:
                put = self._mirror.publish(stage)
            except OSError as exc:
                raise RavlaError(
                    f"cannot put stage '{stage}' on the object store ({type(exc).__name__}: {exc}); "
                    "its manifest was not written, so the stage runs again next time",
                    where=f"{self.url}/{stage}",
                ) from None
        log.info("%s/%s: put %d file(s), manifest.json last", self.url, stage, len(put))


def _reopen(cls: type, options: Any, where: str) -> ZarrStore:
    return cls(options, path=where)


def _fill_buffer(g: zarr.Group, data: BufferData) -> None:
    for field in BufferData.ARRAYS:
        a = np.asarray(getattr(data, field))
        if field == "task":
            arr = g.create_array(field, shape=a.shape, dtype=str, chunks=(max(1, min(len(a), 4096)),))
            if len(a):
                arr[:] = a.astype(str)
            continue
        chunks = (max(1, min(len(a), 256)), *a.shape[1:])
        arr = g.create_array(field, shape=a.shape, dtype=a.dtype, chunks=chunks, compressors=ZstdCodec(level=3))
        if len(a):
            arr[:] = a
    hashes = data.segment_hashes()
    h = g.create_array("sha256", shape=hashes.shape, dtype=str, chunks=(max(1, min(len(hashes), 4096)),))
    if len(hashes):
        h[:] = hashes.astype(str)


def _buffer_attrs(data: BufferData) -> dict[str, Any]:
    return {"attrs": data.attrs, "n": len(data), "attrs_sha256": attrs_hash(data.attrs)}
