"""Success statistics: rates with Wilson 95% intervals, per task, per task group and on average.

The paper reports success per held-out task and their plain mean ("Average" in tables 1 and 2 is
the mean of the per-task success columns, not of the sub-goal columns). With the same number of
trials per task that mean equals the pooled rate, so the average's interval is the Wilson
interval of the pooled trials.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

EVALUATION = "evaluation.json"  # what the evaluate stage writes under its directory and the report stage reads
Z95 = 1.959963984540054  # two-sided 95% normal quantile


def wilson(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) when there are no trials."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


@dataclass(frozen=True)
class Rate:
    successes: int
    trials: int

    @property
    def value(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    @property
    def ci95(self) -> tuple[float, float]:
        return wilson(self.successes, self.trials)

    def dump(self) -> dict[str, Any]:
        lo, hi = self.ci95
        return {"rate": self.value, "successes": self.successes, "trials": self.trials, "ci95": [lo, hi]}


@dataclass(frozen=True)
class Trial:
    """The outcome of one closed-loop rollout."""

    task: str
    seed: int
    success: bool
    subgoal: bool
    steps: int  # control steps executed
    chunks: int  # policy calls

    def dump(self) -> dict[str, Any]:
        return asdict(self)


def rates(
    trials: Iterable[Trial],
    tasks: Sequence[str],
    groups: Mapping[str, Sequence[str]],
    average: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Per task, per group and average success and sub-goal rates of one method's trials; the
    average over ``average`` (default: all ``tasks``)."""
    trials = list(trials)
    per_task: dict[str, dict[str, Any]] = {}
    for task in tasks:
        mine = [t for t in trials if t.task == task]
        per_task[task] = {
            "success": Rate(sum(t.success for t in mine), len(mine)).dump(),
            # a success implies its sub-goal was reached, even where the predicate no longer holds
            "subgoal": Rate(sum(t.subgoal or t.success for t in mine), len(mine)).dump(),
        }
    per_group: dict[str, dict[str, Any]] = {}
    for name, members in groups.items():
        mine = [t for t in trials if t.task in set(members)]
        if mine:
            per_group[name] = _pooled(mine, [m for m in members if m in per_task], per_task)
    pooled = list(tasks) if average is None else [t for t in tasks if t in set(average)]
    mine = [t for t in trials if t.task in set(pooled)]
    return {"tasks": per_task, "groups": per_group, "average": _pooled(mine, pooled, per_task)}


def _pooled(trials: list[Trial], tasks: list[str], per_task: dict[str, dict[str, Any]]) -> dict[str, Any]:
    s = Rate(sum(t.success for t in trials), len(trials)).dump()
    g = Rate(sum(t.subgoal or t.success for t in trials), len(trials)).dump()
    # the paper's Average: the mean of per-task rates (equals the pooled rate for equal trial counts)
    s["rate"] = sum(per_task[t]["success"]["rate"] for t in tasks) / len(tasks) if tasks else 0.0
    g["rate"] = sum(per_task[t]["subgoal"]["rate"] for t in tasks) / len(tasks) if tasks else 0.0
    return {"success": s, "subgoal": g}


def summary_stats(values: Sequence[float]) -> dict[str, float | int]:
    """Median, mean, p10 / p90, min / max and count of a list of timings (or any numbers)."""
    if not values:
        return {"n": 0}
    xs = sorted(float(v) for v in values)

    def q(p: float) -> float:
        i = p * (len(xs) - 1)
        lo, hi = math.floor(i), math.ceil(i)
        return xs[lo] + (xs[hi] - xs[lo]) * (i - lo)

    return {
        "n": len(xs),
        "median": q(0.5),
        "mean": sum(xs) / len(xs),
        "p10": q(0.1),
        "p90": q(0.9),
        "min": xs[0],
        "max": xs[-1],
    }


def weight_stats(weights: Sequence[float], cap: float | None) -> dict[str, Any]:
    """RICL's interpolation weight w per query: summary_stats plus the share below 0.5 and at the cap."""
    if not weights:
        return {"n": 0}
    w = [float(x) for x in weights]
    out: dict[str, Any] = {**summary_stats(w), "below_half": sum(x < 0.5 for x in w) / len(w), "cap": cap}
    out["at_cap"] = sum(x >= cap - 1e-6 for x in w) / len(w) if cap is not None else 0.0
    return out
