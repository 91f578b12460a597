"""Retrieval alignment accuracy (docs/evaluation.md; figure 5 of the paper made quantitative).

For two demonstrations a, b of one held-out task: for every segment of a, retrieve the top-1
segment of b by cosine similarity of the retrieval keys; it counts as aligned when it lies within
``tolerance`` strides (±1 by default) of the segment of b that DTW over the action sequences pairs
with it (``ravla.data.dtw.aligned_pairs``, the same pairs the behavioural alignment loss trains on).
Over all ordered pairs of a task's context demonstrations.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations
from typing import Any

import numpy as np

from ravla.data.dtw import aligned_pairs


@dataclass
class KeyedSegments:
    """What alignment needs of a buffer (a ``BufferData`` has these too): N segments."""

    keys: np.ndarray  # (N, key_dim) retrieval keys
    episode: np.ndarray  # (N,) int64 episode index in the episode store
    t: np.ndarray  # (N,) int64 first step of the segment
    task: np.ndarray  # (N,) str

    def __len__(self) -> int:
        return int(self.keys.shape[0])


def pair_accuracy(
    keys_a: np.ndarray,  # (Na, D) retrieval keys of a's segments, in start order
    keys_b: np.ndarray,  # (Nb, D)
    actions_a: np.ndarray,  # (Ta, A)
    actions_b: np.ndarray,  # (Tb, A)
    starts_a: np.ndarray,  # (Na,) first step of each segment of a
    starts_b: np.ndarray,  # (Nb,)
    tolerance: int = 1,
) -> tuple[int, int]:
    """(aligned, segments) for a's segments retrieved in b."""
    ok, n, _ = _pair(keys_a, keys_b, actions_a, actions_b, starts_a, starts_b, tolerance)
    return ok, n


def _pair(keys_a, keys_b, actions_a, actions_b, starts_a, starts_b, tolerance) -> tuple[int, int, float]:
    """(aligned, segments, expected aligned count of a uniformly random top-1)."""
    a = keys_a / np.maximum(np.linalg.norm(keys_a, axis=1, keepdims=True), 1e-12)
    b = keys_b / np.maximum(np.linalg.norm(keys_b, axis=1, keepdims=True), 1e-12)
    top1 = (a @ b.T).argmax(axis=1)  # (Na,)
    want = aligned_pairs(actions_a, actions_b, starts_a, starts_b)[:, 1]  # (Na,)
    nb = len(keys_b)
    window = np.minimum(want + tolerance, nb - 1) - np.maximum(want - tolerance, 0) + 1  # (Na,) hits possible
    return int((np.abs(top1 - want) <= tolerance).sum()), int(len(top1)), float((window / nb).sum())


def buffer_alignment(
    buffer: Any,
    actions: dict[int, np.ndarray],
    tasks: list[str],
    *,
    tolerance: int = 1,
    max_pairs: int | None = None,
) -> dict[str, Any]:
    """Alignment accuracy per task and overall, from a buffer's keys and its episodes' actions.

    ``buffer``: a ``BufferData`` or :class:`KeyedSegments`. ``actions`` maps episode index → (T, A)
    action sequence of the episodes whose segments are in ``buffer``; only tasks with at least two
    episodes there are measured.
    """
    per_task: dict[str, dict[str, Any]] = {}
    total_ok = total_n = 0
    total_chance = 0.0
    for task in tasks:
        eps = sorted(
            {int(e) for e, t in zip(buffer.episode, buffer.task, strict=True) if str(t) == task and int(e) in actions}
        )
        pairs = list(permutations(eps, 2))[: max_pairs or None]
        ok = n = 0
        chance = 0.0
        for ea, eb in pairs:
            ia, ib = _rows(buffer, ea), _rows(buffer, eb)
            o, m, c = _pair(
                np.asarray(buffer.keys[ia]),
                np.asarray(buffer.keys[ib]),
                actions[ea],
                actions[eb],
                np.asarray(buffer.t[ia]),
                np.asarray(buffer.t[ib]),
                tolerance,
            )
            ok, n, chance = ok + o, n + m, chance + c
        if n:
            per_task[task] = {
                "accuracy": ok / n,
                "chance": chance / n,
                "aligned": ok,
                "segments": n,
                "pairs": len(pairs),
            }
            total_ok, total_n, total_chance = total_ok + ok, total_n + n, total_chance + chance
    # chance: the accuracy of a top-1 drawn uniformly from the other demonstration's segments
    return {
        "tasks": per_task,
        "accuracy": total_ok / total_n if total_n else None,
        "chance": total_chance / total_n if total_n else None,
        "aligned": total_ok,
        "segments": total_n,
        "tolerance_strides": tolerance,
    }


def _rows(buffer: Any, episode: int) -> np.ndarray:
    rows = np.flatnonzero(buffer.episode == episode)
    return rows[np.argsort(buffer.t[rows], kind="stable")]
