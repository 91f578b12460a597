"""The segments of a set of episodes (appendix B slicing) and reading what a stage needs of them.

A segment is (V_t, L, s_t, A_t) at t = 0, s, 2s, …: the observation and state at its first step
and the action chunk from there (padded past the episode's end, with a mask).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ravla.data.episode import IMAGE_PREFIX
from ravla.data.segments import segment_starts, slice_chunks
from ravla.store.base import EpisodeStore


@dataclass
class Segments:
    episode: np.ndarray  # (N,) int64 episode index in the store
    t: np.ndarray  # (N,) int64 first step within the episode
    frame: np.ndarray  # (N,) int64 global frame index of that step
    task: np.ndarray  # (N,) object str
    instruction: list[str]  # N instructions
    states: np.ndarray  # (N, S) float32 s_t
    chunks: np.ndarray  # (N, h, A) float32 A_t, raw units
    mask: np.ndarray  # (N, h) bool
    cameras: list[str]

    def __len__(self) -> int:
        return int(self.episode.shape[0])


def cameras_of(episodes: EpisodeStore) -> list[str]:
    return sorted(k[len(IMAGE_PREFIX) :] for k in episodes.keys() if k.startswith(IMAGE_PREFIX))


def episode_actions(episodes: EpisodeStore, i: int) -> np.ndarray:
    """(T, A) float32 actions of episode i."""
    frames = np.arange(episodes.episode_start(i), int(episodes.episode_ends[i]))
    return episodes.read("action", frames).astype(np.float32)


def segments_of(episodes: EpisodeStore, indices: list[int], horizon: int, stride: int) -> Segments:
    ep, ts, fr, tasks, instr, states, chunks, masks = [], [], [], [], [], [], [], []
    for i in indices:
        meta = episodes.meta(i)
        start = episodes.episode_start(i)
        frames = np.arange(start, int(episodes.episode_ends[i]))
        actions = episodes.read("action", frames).astype(np.float32)
        state = episodes.read("state", frames).astype(np.float32)
        st = segment_starts(len(frames), horizon, stride)
        c, m = slice_chunks(actions, st, horizon)
        ep.append(np.full(len(st), i, dtype=np.int64))
        ts.append(st)
        fr.append(start + st)
        tasks.extend([meta.task] * len(st))
        instr.extend([meta.instruction] * len(st))
        states.append(state[st])
        chunks.append(c)
        masks.append(m)
    if not ep:
        raise ValueError("no episodes")
    return Segments(
        np.concatenate(ep),
        np.concatenate(ts),
        np.concatenate(fr),
        np.array(tasks, dtype=object),
        instr,
        np.concatenate(states),
        np.concatenate(chunks),
        np.concatenate(masks),
        cameras_of(episodes),
    )


def read_images(episodes: EpisodeStore, segments: Segments, ids: np.ndarray) -> dict[str, np.ndarray]:
    """{camera: uint8 (n, H, W, 3)} at the first step of segments ``ids``."""
    frames = segments.frame[ids]
    return {cam: episodes.read(IMAGE_PREFIX + cam, frames) for cam in segments.cameras}


def image_batches(
    episodes: EpisodeStore,
    segments: Segments,
    batch: int,
    progress: Callable[..., Any] | None = None,
    desc: str = "encode",
) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """Every segment's first-step images, ``batch`` segments at a time: (ids, {camera: uint8 (n, H, W, 3)}),
    through ``progress`` (a tqdm-like wrapper) when given."""
    starts = range(0, len(segments), batch)
    for s in progress(starts, total=len(starts), desc=desc) if progress else starts:
        ids = np.arange(s, min(s + batch, len(segments)))
        yield ids, read_images(episodes, segments, ids)
