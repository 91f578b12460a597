"""Retrieval in the rollouts, over time: the closed-loop counterpart of ``ravla report diagnose``.

``report diagnose`` queries the buffer with demonstration frames; a rollout queries it with the
frames the policy itself brought about. Each chunk's top-1 retrieval is kept as a
:class:`Retrieval` (the step it was planned at, whether it came from the running task, the
segment's start frame in its demonstration, its distance in retrieval space). :func:`summarise`
turns a method's rollouts into counts and shares:

* ``by_fifth``: chunks planned in each fifth of the step budget, the share retrieved from the
  running task, the mean |segment start − rollout step| over those (``abs_lag``, in control steps:
  how far the retrieved phase is from the rollout's elapsed time), the mean distance and the mean
  ``deviation`` (per executed step, the ℓ2 distance in normalised action units between the chunk the
  policy executed and the top-1 retrieved chunk A'_1: 0 for ``replay``, how far a head moves off the
  behaviour it retrieved);
* ``first_chunk_same_task``: the share of trials whose first chunk retrieved the running task;
* ``by_outcome``: the same-task share in successful and in failed trials;
* ``tasks``: per task, the same-task share and its first-chunk share.

Every mean carries its count, so :func:`merge` combines folds exactly.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

BINS = 5


@dataclass(frozen=True)
class Retrieval:
    step: int  # control steps executed before this chunk was planned
    same_task: bool  # the top-1 segment is from the task being run
    segment_t: int  # that segment's start frame in its demonstration (−1: unknown)
    distance: float  # its ℓ2 distance to the query in retrieval space (NaN: unknown)
    # mean ℓ2 distance (normalised action units) between the executed steps and that segment's chunk
    deviation: float = float("nan")


@dataclass(frozen=True)
class Trace:
    """One rollout's retrievals, with what they are summarised against."""

    task: str
    budget: int  # the rollout's step budget
    success: bool
    retrievals: Sequence[Retrieval]


def _share(num: int, den: int) -> float | None:
    return num / den if den else None


class _Acc:
    """Counts and sums of one cell; ``dump`` gives means with their counts."""

    def __init__(self) -> None:
        self.chunks = self.same = self.lagged = self.measured = self.deviated = 0
        self.lag_sum = self.dist_sum = self.dev_sum = 0.0

    def add(self, r: Retrieval) -> None:
        self.chunks += 1
        if r.same_task:
            self.same += 1
            if r.segment_t >= 0:
                self.lagged += 1
                self.lag_sum += abs(r.segment_t - r.step)
        if r.distance == r.distance:  # not NaN
            self.measured += 1
            self.dist_sum += r.distance
        if r.deviation == r.deviation:
            self.deviated += 1
            self.dev_sum += r.deviation

    def dump(self) -> dict[str, Any]:
        return {
            "chunks": self.chunks,
            "same_task": _share(self.same, self.chunks),
            "abs_lag": self.lag_sum / self.lagged if self.lagged else None,
            "lagged": self.lagged,
            "distance": self.dist_sum / self.measured if self.measured else None,
            "measured": self.measured,
            "deviation": self.dev_sum / self.deviated if self.deviated else None,
            "deviated": self.deviated,
        }


def summarise(traces: Iterable[Trace]) -> dict[str, Any] | None:
    """A method's closed-loop retrieval record (module docstring); None when nothing was retrieved."""
    total, bins = _Acc(), [_Acc() for _ in range(BINS)]
    outcome = {"success": _Acc(), "failure": _Acc()}
    tasks: dict[str, _Acc] = {}
    first: dict[str, list[int]] = {}  # task -> [trials, first chunk from the running task]
    for tr in traces:
        if not tr.retrievals:
            continue
        t_acc = tasks.setdefault(tr.task, _Acc())
        f = first.setdefault(tr.task, [0, 0])
        f[0] += 1
        f[1] += int(tr.retrievals[0].same_task)
        for r in tr.retrievals:
            b = min(BINS - 1, max(0, r.step * BINS // max(tr.budget, 1)))
            for acc in (total, bins[b], outcome["success" if tr.success else "failure"], t_acc):
                acc.add(r)
    if not total.chunks:
        return None
    trials, firsts = sum(v[0] for v in first.values()), sum(v[1] for v in first.values())
    return {
        **total.dump(),
        "trials": trials,
        "first_chunk_same_task": _share(firsts, trials),
        "by_fifth": [b.dump() for b in bins],
        "by_outcome": {k: v.dump() for k, v in outcome.items()},
        "tasks": {
            t: {**a.dump(), "trials": first[t][0], "first_chunk_same_task": _share(first[t][1], first[t][0])}
            for t, a in tasks.items()
        },
    }


def _merge_cells(cells: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Cells of :func:`summarise` combined by their counts."""
    chunks = sum(c.get("chunks", 0) for c in cells)
    lagged = sum(c.get("lagged", 0) for c in cells)
    measured = sum(c.get("measured", 0) for c in cells)
    deviated = sum(c.get("deviated", 0) for c in cells)
    same = sum((c.get("same_task") or 0.0) * c.get("chunks", 0) for c in cells)
    out: dict[str, Any] = {
        "chunks": chunks,
        "same_task": same / chunks if chunks else None,
        "abs_lag": sum((c.get("abs_lag") or 0.0) * c.get("lagged", 0) for c in cells) / lagged if lagged else None,
        "lagged": lagged,
        "distance": (
            sum((c.get("distance") or 0.0) * c.get("measured", 0) for c in cells) / measured if measured else None
        ),
        "measured": measured,
        "deviation": (
            sum((c.get("deviation") or 0.0) * c.get("deviated", 0) for c in cells) / deviated if deviated else None
        ),
        "deviated": deviated,
    }
    if any("trials" in c for c in cells):
        trials = sum(c.get("trials", 0) for c in cells)
        firsts = sum((c.get("first_chunk_same_task") or 0.0) * c.get("trials", 0) for c in cells)
        out["trials"], out["first_chunk_same_task"] = trials, (firsts / trials if trials else None)
    return out


def merge(
    parts: Sequence[dict[str, Any] | None], rename: Sequence[dict[str, str]] | None = None
) -> dict[str, Any] | None:
    """Several folds' records as one (``rename``: per part, its task ids in the merged record)."""
    got = [(p, (rename[i] if rename else {})) for i, p in enumerate(parts) if p]
    if not got:
        return None
    tasks: dict[str, list[dict[str, Any]]] = {}
    for p, key in got:
        for t, cell in (p.get("tasks") or {}).items():
            tasks.setdefault(key.get(t, t), []).append(cell)
    return {
        **_merge_cells([p for p, _ in got]),
        "by_fifth": [_merge_cells([p["by_fifth"][i] for p, _ in got]) for i in range(BINS)],
        "by_outcome": {
            k: _merge_cells([p["by_outcome"][k] for p, _ in got if k in (p.get("by_outcome") or {})])
            for k in ("success", "failure")
        },
        "tasks": {t: _merge_cells(cells) for t, cells in tasks.items()},
    }
