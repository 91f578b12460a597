"""The store: the contract between stages.

One store per spec ``name`` holds the episode store, the context buffers, a manifest (layout,
ravla version, normalisation statistics) and a directory per stage for its outputs. Backends
(entry-point group ``ravla.stores``) implement the two small interfaces below; ``zarr`` and
``memory`` are built in.

Writes take the store's exclusive writer lock (``with store.writer(): ...``); one process writes
at a time, readers never need a lock and never see a partial episode.
"""

from __future__ import annotations

import hashlib
import json
from abc import ABC, abstractmethod
from collections.abc import Iterable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ravla.data.episode import Episode, EpisodeMeta
from ravla.errors import RavlaError

LAYOUT = "ravla/1"  # bumped when the on-disk layout changes; a store of another layout is refused
# the stage directories of a store, in the order compose runs them (ravla.stages.STAGE_NAMES, checked by a test)
STAGE_DIRS = ("collect", "pretrain", "encode", "fit-retriever", "fit-policy", "evaluate", "report")


class EpisodeStore(ABC):
    """Episodes concatenated along time under ``data/<key>``; ``meta/episode_ends`` commits them."""

    @abstractmethod
    def __len__(self) -> int: ...

    @property
    @abstractmethod
    def episode_ends(self) -> np.ndarray: ...  # (n_episodes,) int64, cumulative

    @abstractmethod
    def keys(self) -> list[str]: ...

    @abstractmethod
    def meta(self, i: int) -> EpisodeMeta: ...

    @abstractmethod
    def read(self, key: str, frames: np.ndarray) -> np.ndarray:
        """Rows of ``data/<key>`` at global frame indices ``frames`` (any order, repeats allowed)."""

    @abstractmethod
    def append(self, episode: Episode) -> int:
        """Add one episode (validated, hashed), committed last; returns its index. Needs the lock."""

    @abstractmethod
    def extend(self, episodes: Iterable[Episode]) -> list[int]:
        """Append episodes as one transaction: all become visible at once, or none. Needs the lock."""

    @abstractmethod
    def stored_hash(self, i: int) -> str:
        """Recompute the sha256 of episode ``i`` from what is stored."""

    # -- derived, shared by every backend ------------------------------------------------------

    @property
    def n_episodes(self) -> int:
        return len(self)

    def episode_lengths(self) -> np.ndarray:
        ends = self.episode_ends
        return np.diff(np.concatenate([[0], ends])).astype(np.int64)

    def episode_start(self, i: int) -> int:
        return 0 if i == 0 else int(self.episode_ends[i - 1])

    def hashes(self) -> set[str]:
        """The content hashes of the committed episodes (what an idempotent import skips)."""
        return {self.meta(i).sha256 for i in range(len(self))}

    def metas(self) -> list[EpisodeMeta]:
        return [self.meta(i) for i in range(len(self))]

    def get(self, i: int, keys: list[str] | None = None) -> Episode:
        if not -len(self) <= i < len(self):
            raise IndexError(f"episode {i} out of range ({len(self)} episodes)")
        i %= len(self)
        frames = np.arange(self.episode_start(i), int(self.episode_ends[i]))
        data = {k: self.read(k, frames) for k in (keys or self.keys())}
        return Episode(data, self.meta(i))

    def select(self, *, split: str | None = None, tasks: list[str] | None = None) -> list[int]:
        """Indices of the episodes of a split and/or a set of tasks."""
        return [
            i
            for i, m in enumerate(self.metas())
            if (split is None or m.split == split) and (tasks is None or m.task in tasks)
        ]


@dataclass
class BufferData:
    """Context-buffer segments: key z' → value (H', s', A') plus provenance. N segments."""

    keys: np.ndarray  # (N, key_dim) float32, retrieval keys z'
    features: np.ndarray  # (N, T, D) float32, cached backbone features H'
    states: np.ndarray  # (N, state_dim) float32, s' at the segment's first step
    chunks: np.ndarray  # (N, h, action_dim) float32, A'
    mask: np.ndarray  # (N, h) bool, False where the chunk is padding past the episode's end
    episode: np.ndarray  # (N,) int64, episode index in the episode store
    t: np.ndarray  # (N,) int64, first step of the segment within its episode
    task: np.ndarray  # (N,) str, task id
    attrs: dict[str, Any] = field(default_factory=dict)

    ARRAYS = ("keys", "features", "states", "chunks", "mask", "episode", "t", "task")

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def segment_hashes(self) -> np.ndarray:
        """sha256 of each segment's rows across all arrays: (N,) str."""
        out = []
        for i in range(len(self)):
            h = hashlib.sha256()
            for name in self.ARRAYS:
                a = getattr(self, name)[i]
                h.update(str(a).encode() if name == "task" else np.ascontiguousarray(a).tobytes())
            out.append(h.hexdigest())
        return np.array(out, dtype=object)

    def subset(self, idx: np.ndarray) -> BufferData:
        return BufferData(**{n: getattr(self, n)[idx] for n in self.ARRAYS}, attrs=dict(self.attrs))

    @classmethod
    def concat(cls, parts: list[BufferData]) -> BufferData:
        return cls(
            **{n: np.concatenate([getattr(p, n) for p in parts]) for n in cls.ARRAYS},
            attrs=dict(parts[0].attrs) if parts else {},
        )


class Store(ABC):
    """Everything a spec's stages read and write."""

    episodes: EpisodeStore
    # its stage directories outlive the process: an output there counts only with its stage's manifest
    # (the memory store's do not; stages called directly on it, in tests and notebooks, write none)
    durable: bool = True

    @abstractmethod
    def writer(self, *, wait: bool = False, timeout: float | None = None) -> AbstractContextManager[None]:
        """The exclusive writer lock; a second writer gets a RavlaError (or waits when ``wait``)."""

    @abstractmethod
    def manifest(self) -> dict[str, Any]: ...

    @abstractmethod
    def update_manifest(self, **entries: Any) -> None: ...

    @abstractmethod
    def write_buffer(self, name: str, data: BufferData) -> None:
        """Store (replace) a context buffer with its per-segment hashes. Needs the lock."""

    @abstractmethod
    def read_buffer(self, name: str, *, verify: bool = True) -> BufferData:
        """Load a buffer; a segment whose hash does not match is a RavlaError."""

    @abstractmethod
    def buffers(self) -> list[str]: ...

    @abstractmethod
    def buffer_problems(self, name: str) -> list[str]:
        """Segments whose stored hash differs from their content, named."""

    @abstractmethod
    def stage_dir(self, stage: str) -> Path:
        """A directory for a stage's files (checkpoints, reports), created on demand."""

    def publish_stage(self, stage: str) -> None:  # noqa: B027  (a no-op for a local store)
        """Make what a stage wrote under ``stage_dir(stage)`` part of the store, its manifest.json last.

        A no-op where ``stage_dir`` is the store itself (a local directory, memory); on an object
        store it puts the local staging copy back (``ravla.store.staging``)."""

    def stage_root(self) -> Path | None:
        """The directory holding the stage directories (None: a backend without them)."""
        return None

    def buffer_digest(self, name: str) -> str:
        """One hash for a buffer as stored: its segments' hashes and its attrs' (what checkpoints record)."""
        data = self.read_buffer(name)
        return buffer_digest(data.segment_hashes(), attrs_hash(data.attrs))

    def verify(self) -> list[str]:
        """The episode index if it does not check out, else every episode and segment whose content no
        longer matches its hash, and every stage output (checkpoints, cached features) whose bytes,
        own hash or inputs do not check out, named."""
        problems = []
        try:
            n = len(self.episodes)
        except RavlaError as exc:  # the index itself: nothing past it can be trusted
            problems.append(str(exc))
            n = 0
        damaged: set[str] = set()  # an unreadable metadata chunk fails every episode in it: named once
        for i in range(n):
            try:
                want = self.episodes.meta(i).sha256
            except RavlaError as exc:
                if str(exc) not in damaged:
                    damaged.add(str(exc))
                    problems.append(f"episode {i}: {exc}")
                continue
            try:
                got = self.episodes.stored_hash(i)
            except Exception as exc:  # a corrupted chunk fails to decode
                problems.append(f"episode {i}: unreadable ({type(exc).__name__}: {exc})")
                continue
            if got != want:
                problems.append(f"episode {i} ({self.episodes.meta(i).task}): hash mismatch")
        for name in self.buffers():
            problems.extend(self.buffer_problems(name))
        from ravla.store.artifacts import stage_problems

        problems.extend(stage_problems(self))
        return problems


def buffer_digest(segment_hashes: Any, attrs_sha: str | None) -> str:
    h = hashlib.sha256()
    for s in segment_hashes:
        h.update(f"{s}\n".encode())
    h.update(str(attrs_sha).encode())
    return h.hexdigest()


def attrs_hash(attrs: dict[str, Any]) -> str:
    """sha256 of a buffer's attrs (normalisation, segments, retriever) in their JSON form."""
    plain = json.loads(json.dumps(attrs, default=str))  # as they read back from the store
    return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()


def buffer_problems(name: str, data: BufferData, stored: np.ndarray, stored_attrs: str | None = None) -> list[str]:
    """Name every segment of buffer ``name`` whose content no longer matches its stored hash, and its
    attrs if they no longer match theirs (``stored_attrs`` None: a buffer written before they had one)."""
    if len(stored) != len(data):
        return [f"buffer '{name}': {len(data)} segments but {len(stored)} hashes"]
    problems = []
    if stored_attrs is not None and attrs_hash(data.attrs) != stored_attrs:
        problems.append(
            f"buffer '{name}': its attrs (normalisation, segments, retriever) changed since it "
            "was written: hash mismatch"
        )
    got = data.segment_hashes()
    bad = np.flatnonzero(got != stored)
    return problems + [
        f"buffer '{name}' segment {i} (episode {int(data.episode[i])}, t {int(data.t[i])}, task {data.task[i]}): "
        "hash mismatch"
        for i in bad
    ]
