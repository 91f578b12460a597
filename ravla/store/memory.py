"""The memory backend: the same interfaces over dicts of numpy arrays, for tests and notebooks.

Nothing outlives the process; stage files go to a temporary directory.
"""

from __future__ import annotations

import tempfile
import threading
from collections.abc import Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager
from copy import deepcopy
from pathlib import Path
from typing import Any

import numpy as np

from ravla.data.episode import Episode, EpisodeMeta, check_episode, episode_hash
from ravla.errors import RavlaError
from ravla.registry import Options
from ravla.store.base import BufferData, EpisodeStore, Store, attrs_hash, buffer_digest, buffer_problems
from ravla.store.manifest import new_manifest


class MemoryEpisodes(EpisodeStore):
    def __init__(self) -> None:
        self._data: dict[str, list[np.ndarray]] = {}
        self._joined: dict[str, np.ndarray] = {}
        self._ends: list[int] = []
        self._metas: list[EpisodeMeta] = []

    @property
    def episode_ends(self) -> np.ndarray:
        return np.asarray(self._ends, dtype=np.int64)

    def __len__(self) -> int:
        return len(self._ends)

    def keys(self) -> list[str]:
        return sorted(self._data)

    def meta(self, i: int) -> EpisodeMeta:
        return self._metas[i]

    def read(self, key: str, frames: np.ndarray) -> np.ndarray:
        if key not in self._data:
            raise RavlaError(f"no array '{key}' in the episode store (keys: {', '.join(self.keys())})")
        if key not in self._joined:
            self._joined[key] = np.concatenate(self._data[key])
        return self._joined[key][np.asarray(frames, dtype=np.int64)]

    def stored_hash(self, i: int) -> str:
        return episode_hash(self.get(i).data)

    def extend(self, episodes: Iterable[Episode]) -> list[int]:
        saved = ({k: list(v) for k, v in self._data.items()}, list(self._ends), list(self._metas))
        try:
            return [self.append(ep) for ep in episodes]
        except BaseException:
            self._data, self._ends, self._metas = saved
            self._joined.clear()
            raise

    def append(self, episode: Episode) -> int:
        where = f"memory store (episode {len(self)}, task {episode.meta.task})"
        check_episode(episode, where=where)
        if self._ends and sorted(self._data) != sorted(episode.data):
            raise RavlaError(
                f"episode keys {sorted(episode.data)} differ from the store's {sorted(self._data)}", where=where
            )
        for key, value in episode.data.items():
            if self._ends:
                ref = self._data[key][0]
                if ref.shape[1:] != value.shape[1:] or ref.dtype != value.dtype:
                    raise RavlaError(
                        f"'{key}' is {value.dtype} {value.shape[1:]} per step; the store holds "
                        f"{ref.dtype} {ref.shape[1:]}",
                        where=where,
                    )
        for key, value in episode.data.items():
            self._data.setdefault(key, []).append(np.array(value, copy=True))
        self._joined.clear()
        self._metas.append(EpisodeMeta(**{**episode.meta.dump(), "sha256": episode_hash(episode.data)}))
        self._ends.append((self._ends[-1] if self._ends else 0) + len(episode))
        return len(self._ends) - 1


class MemoryStore(Store):
    durable = False

    class Options(Options):
        pass

    def __init__(self, options: MemoryStore.Options | None = None, *, name: str | None = None, **_: Any):
        self.options = options or MemoryStore.Options()
        self.name = name or "memory"
        self.episodes = MemoryEpisodes()
        self._manifest = new_manifest("memory")
        self._buffers: dict[str, tuple[BufferData, np.ndarray, str]] = {}
        self._tmp = tempfile.TemporaryDirectory(prefix=f"ravla-{self.name}-")
        self._lock = threading.RLock()

    @contextmanager
    def _hold(self, wait: bool, timeout: float | None) -> Iterator[None]:
        ok = self._lock.acquire(blocking=wait, timeout=-1 if timeout is None else timeout)
        if not ok:
            raise RavlaError("another writer holds this memory store; one writer at a time")
        try:
            yield
        finally:
            self._lock.release()

    def writer(self, *, wait: bool = False, timeout: float | None = None) -> AbstractContextManager[None]:
        return self._hold(wait, timeout)

    def manifest(self) -> dict[str, Any]:
        return dict(self._manifest)

    def update_manifest(self, **entries: Any) -> None:
        self._manifest.update(entries)

    def write_buffer(self, name: str, data: BufferData) -> None:
        copy = data.subset(np.arange(len(data)))
        copy.attrs = deepcopy(data.attrs)  # nothing the caller changes later reaches the stored buffer
        self._buffers[name] = (copy, copy.segment_hashes(), attrs_hash(copy.attrs))

    def read_buffer(self, name: str, *, verify: bool = True) -> BufferData:
        if name not in self._buffers:
            raise RavlaError(f"no buffer '{name}'; buffers: {', '.join(self.buffers()) or 'none'}")
        data, stored, attrs_sha = self._buffers[name]
        if verify:
            problems = buffer_problems(name, data, stored, attrs_sha)
            if problems:
                raise RavlaError(problems[0])
        out = data.subset(np.arange(len(data)))
        out.attrs = deepcopy(data.attrs)
        return out

    def buffers(self) -> list[str]:
        return sorted(self._buffers)

    def buffer_problems(self, name: str) -> list[str]:
        data, stored, attrs_sha = self._buffers[name]
        return buffer_problems(name, data, stored, attrs_sha)

    def buffer_digest(self, name: str) -> str:
        _, stored, attrs_sha = self._buffers[name]
        return buffer_digest(stored, attrs_sha)

    def stage_root(self) -> Path:
        return Path(self._tmp.name)

    def stage_dir(self, stage: str) -> Path:
        d = Path(self._tmp.name) / stage
        d.mkdir(parents=True, exist_ok=True)
        return d
