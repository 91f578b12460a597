"""LIBERO's task suites as ravla tasks: ids, upstream instructions, step budgets, init states.

Task ids are ``<suite>.<upstream task name>``, e.g. ``libero_goal.put_the_bowl_on_the_stove``;
group names are the suite names. The order inside a suite is upstream's (task order index 0).
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from ravla.embodiment import TaskInfo
from ravla_libero.paths import libero

# Control steps before a rollout counts as failed, per suite: the protocol (spatial and
# object 280, goal 300, libero_10 520; libero_90 400 as in openpi's LIBERO evaluation).
MAX_STEPS = {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")  # the four of the paper's table 1
OPTIONAL_SUITES = ("libero_90",)


@dataclass(frozen=True)
class LiberoTask:
    info: TaskInfo
    suite: str
    index: int  # position in the upstream suite
    name: str  # upstream task name (the bddl file's stem)
    bddl: Path
    init_states: Path  # upstream's fixed init states, a (50, state_dim) float64 array in a torch pickle
    goal: tuple[
        tuple[str, ...], ...
    ]  # the bddl goal in execution order, e.g. (("on", "akita_black_bowl_1", "plate_1"),)


def _goal(bddl: Path) -> tuple[tuple[str, ...], ...]:
    """The conjunction in the bddl ``(:goal (And ...))``, lower-cased predicate first."""
    text = bddl.read_text()
    body = text[text.index("(:goal") :]
    body = body[body.index("(And") + 4 :]
    out, depth, cur = [], 0, ""
    for ch in body:
        if ch == "(":
            depth += 1
            cur = ""
        elif ch == ")":
            if depth == 0:
                break
            depth -= 1
            if cur.strip():
                words = cur.split()
                out.append((words[0].lower(), *words[1:]))
            cur = ""
        elif depth == 1:
            cur += ch
    return tuple(out)


def execution_order(goal: tuple[tuple[str, ...], ...]) -> tuple[tuple[str, ...], ...]:
    """The conjuncts in the order a person does them: closing a drawer or door comes last."""
    return tuple(sorted(goal, key=lambda g: g[0] == "close"))  # stable: otherwise upstream's order


@cache
def suite_tasks(suite: str) -> tuple[LiberoTask, ...]:
    mod = libero()
    from libero.libero import benchmark

    with contextlib.redirect_stdout(io.StringIO()):  # upstream prints "[info] using task orders ..."
        bench = benchmark.get_benchmark_dict()[suite](task_order_index=0)
    root_bddl, root_init = Path(mod.get_libero_path("bddl_files")), Path(mod.get_libero_path("init_states"))
    out = []
    for i in range(bench.get_num_tasks()):
        t = bench.get_task(i)
        bddl = root_bddl / t.problem_folder / t.bddl_file
        goal = execution_order(_goal(bddl))
        info = TaskInfo(
            id=f"{suite}.{t.name}",
            instruction=t.language,
            max_steps=MAX_STEPS[suite],
            subgoal=" ".join(goal[0]) if len(goal) > 1 else None,  # the first conjunct done
        )
        out.append(LiberoTask(info, suite, i, t.name, bddl, root_init / t.problem_folder / t.init_states_file, goal))
    return tuple(out)


@cache
def init_states(path: Path) -> np.ndarray:
    """Upstream's fixed init states (n, state_dim); the files are torch pickles of numpy arrays, read
    with ``weights_only=True`` and only numpy's array reconstruction allowed (nothing else runs)."""
    import torch
    from numpy._core.multiarray import _reconstruct

    allowed = [(_reconstruct, "numpy.core.multiarray._reconstruct"), np.ndarray, np.dtype, type(np.dtype(np.float64))]
    with torch.serialization.safe_globals(allowed):
        return np.asarray(torch.load(path, weights_only=True))
