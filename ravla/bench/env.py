"""``ravla bench env``: how fast an embodiment steps, renders and makes demonstrations, on one core.

For each task (any embodiment, built through the registry):

- env steps/s with every camera rendered, and without rendering (a step = whatever the embodiment
  does per control step; for the UR5e twin: IK, the physics substeps of one 10 Hz step, and the
  cameras). Actions come from the task's expert, so contacts are those of real demonstrations;
  only ``env.step`` is timed.
- expert success over ``--expert-seeds`` seeds (physics only: rendering does not change the
  physics), with the mean, shortest and longest episode.
- the ``replay`` reference: for each seed, the actions of the nearest other successful
  demonstration of the same task, replayed open-loop from this seed's start. "Nearest" is by
  initial state: the robot's state at step 0 and, when the environment offers it, its privileged
  ``layout()`` (the poses that define the task instance), each dimension scaled by its spread
  over the seeds. It says how far copying one demonstration gets on a new instance; a twin where
  it gets as far as the expert cannot tell retrieval-guided policies from replay.
- the ``random`` reference: uniformly random actions in the embodiment's action space, a fresh
  draw per step, seeded per trial (``ravla.evaluate.scripted.RandomPolicy``, the evaluation's
  ``random`` row), over the same seeds and each task's own step budget (physics only). A task it
  solves is solved by chance: bumping into things is not the task.
- demonstrations per minute: successful rendered rollouts through the ``scripted`` source's
  rollout, building and resetting environments included.

The process is pinned to one CPU core and torch / llvmpipe to one thread, so the figures are per
core. Each rate is given per wall-clock second and per CPU second of this process: on a machine
shared with other work the wall figure drops while the CPU figure (what one free core would do)
does not. Output: a rich table and one JSON line.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import typer
import yaml
from rich.console import Console
from rich.table import Table

from ravla.errors import RavlaError


def pin_one_core() -> str:
    """Pin this process to one core and one thread per library; returns a description."""
    os.environ["LP_NUM_THREADS"] = "1"  # llvmpipe (Mesa's CPU GL) rasterises on this many threads
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"cpu {cpu}"
    except (AttributeError, OSError):
        return "unpinned"


def _embodiment(kind: str | None, overrides: list[str]) -> Any:
    from ravla.registry import registry
    from ravla.spec import section_default

    section: dict[str, Any] = {"kind": kind} if kind else section_default("embodiment")
    for o in overrides:
        key, sep, value = o.partition("=")
        if not sep:
            raise RavlaError(f"expected key=value, got '{o}'", where="--option")
        section[key.strip()] = yaml.safe_load(value)
    reg = registry()
    return reg.build("embodiments", reg.options("embodiments", section, where="embodiment"))


def _time_steps(emb: Any, task: str, steps: int, render: bool, seed0: int) -> tuple[float, float, int]:
    """Wall and CPU seconds spent in ``env.step`` over ``steps`` expert-driven steps, and the steps done."""
    spent, cpu, done, seed = 0.0, 0.0, 0, seed0
    while done < steps:
        env = emb.make_env(task, seed, render=render)
        try:
            obs = env.reset()
            expert = emb.expert(env)
            for _ in range(env.task.max_steps):
                action = expert.act(obs)
                t0, c0 = time.perf_counter(), time.process_time()
                obs = env.step(action)
                spent += time.perf_counter() - t0
                cpu += time.process_time() - c0
                done += 1
                if done >= steps or env.success():
                    break
        finally:
            env.close()
        seed += 1
    return spent, cpu, done


@dataclass
class Demo:
    seed: int
    start: np.ndarray  # (S,) the robot's state at step 0, then the environment's layout() if it has one
    actions: np.ndarray  # (T, action_dim) the expert's actions
    success: bool


def _start(env: Any, obs: dict[str, Any]) -> np.ndarray:
    layout = getattr(env, "layout", None)
    extra = np.asarray(layout(), dtype=np.float64).reshape(-1) if callable(layout) else np.zeros(0)
    return np.concatenate([np.asarray(obs["state"], dtype=np.float64).reshape(-1), extra])


def expert_demos(emb: Any, task: str, seeds: Iterable[int]) -> list[Demo]:
    """The expert's physics-only rollout at each seed, with the start it began from."""
    from ravla.data.scripted import rollout

    out = []
    for seed in seeds:
        env = emb.make_env(task, seed, render=False)
        try:
            start = _start(env, env.reset())
            data, success = rollout(env, emb.expert(env))
        finally:
            env.close()
        out.append(Demo(seed, start, data["action"], bool(success)))
    return out


def nearest_other(demos: list[Demo]) -> list[int | None]:
    """For each demo, the index of the nearest other successful one by start (each dimension
    divided by its standard deviation over ``demos``), or None when there is none."""
    if not demos:
        return []
    starts = np.stack([d.start for d in demos])
    scale = starts.std(axis=0)
    z = starts / np.where(scale > 1e-9, scale, 1.0)
    dist = np.linalg.norm(z[:, None] - z[None], axis=-1)
    ok = np.array([d.success for d in demos])
    dist[:, ~ok] = np.inf
    np.fill_diagonal(dist, np.inf)
    return [int(j) if np.isfinite(dist[i, j]) else None for i, j in enumerate(dist.argmin(axis=1))]


def replay(emb: Any, task: str, seed: int, actions: np.ndarray) -> bool:
    """Whether ``actions`` (T, action_dim), sent open-loop from ``seed``'s start, reach success."""
    env = emb.make_env(task, seed, render=False)
    try:
        env.reset()
        for a in actions:
            env.step(a)
            if env.success():
                return True
        return False
    finally:
        env.close()


def replay_reference(emb: Any, task: str, demos: list[Demo]) -> tuple[int, int]:
    """(successes, trials) of replaying each seed's nearest other demonstration open-loop."""
    wins, trials = 0, 0
    for d, j in zip(demos, nearest_other(demos), strict=True):
        if j is not None:
            trials += 1
            wins += replay(emb, task, d.seed, demos[j].actions)
    return wins, trials


def random_reference(emb: Any, task: str, seeds: Iterable[int]) -> tuple[int, int]:
    """(successes, trials) of the random reference at each seed, within the task's step budget."""
    from ravla.evaluate.scripted import RandomPolicy

    policy = RandomPolicy(emb)
    wins = trials = 0
    for seed in seeds:
        env = emb.make_env(task, seed, render=False)
        try:
            obs = env.reset()
            policy.start_trial(task, seed)
            trials += 1
            for _ in range(env.task.max_steps):
                for a in policy.infer(obs)["actions"]:
                    obs = env.step(a)
                if env.success():
                    wins += 1
                    break
        finally:
            env.close()
    return wins, trials


def measure(
    emb: Any, tasks: list[str], *, steps: int, expert_seeds: int, demos: int, seed_base: int = 0
) -> dict[str, Any]:
    from ravla.data.scripted import rollout

    rows = []
    for task in tasks:
        r: dict[str, Any] = {"task": task}
        s, c, n = _time_steps(emb, task, steps, True, seed_base)
        r["steps_per_s_rendered"], r["steps_per_cpu_s_rendered"] = round(n / s, 1), round(n / c, 1)
        s, c, n = _time_steps(emb, task, steps, False, seed_base)
        r["steps_per_s_physics"], r["steps_per_cpu_s_physics"] = round(n / s, 1), round(n / c, 1)
        runs = expert_demos(emb, task, range(seed_base, seed_base + expert_seeds))
        lengths = [len(d.actions) for d in runs]
        r["expert_success"] = sum(d.success for d in runs)
        r["expert_seeds"] = expert_seeds
        r["mean_steps"] = round(float(np.mean(lengths)), 1) if lengths else 0.0
        r["min_steps"], r["max_steps"] = (min(lengths), max(lengths)) if lengths else (0, 0)
        r["replay_success"], r["replay_trials"] = replay_reference(emb, task, runs)
        r["random_success"], r["random_trials"] = random_reference(
            emb, task, range(seed_base, seed_base + expert_seeds)
        )
        t0, c0, kept, seed = time.perf_counter(), time.process_time(), 0, seed_base
        while kept < demos and seed < seed_base + 3 * demos:
            env = emb.make_env(task, seed, render=True)
            try:
                _, success = rollout(env, emb.expert(env))
            finally:
                env.close()
            kept += success
            seed += 1
        r["demos_per_min"] = round(60 * kept / (time.perf_counter() - t0), 1)
        r["demos_per_cpu_min"] = round(60 * kept / (time.process_time() - c0), 1)
        rows.append(r)

    def overall(key: str) -> float:  # total steps / total time, over the tasks
        return round(len(rows) * steps / sum(steps / r[key] for r in rows), 1) if rows else 0.0

    summary = {
        k: overall(k)
        for k in ("steps_per_s_rendered", "steps_per_cpu_s_rendered", "steps_per_s_physics", "steps_per_cpu_s_physics")
    }
    summary.update(
        {
            "expert_success_min": min((r["expert_success"] / max(r["expert_seeds"], 1) for r in rows), default=0.0),
            "replay_success_max": max((r["replay_success"] / max(r["replay_trials"], 1) for r in rows), default=0.0),
            "random_success_max": max((r["random_success"] / max(r["random_trials"], 1) for r in rows), default=0.0),
            "demos_per_min": round(float(np.mean([r["demos_per_min"] for r in rows])), 1) if rows else 0.0,
            "demos_per_cpu_min": round(float(np.mean([r["demos_per_cpu_min"] for r in rows])), 1) if rows else 0.0,
        }
    )
    return {"tasks": rows, "summary": summary}


def register(app: typer.Typer) -> None:
    @app.command("env")
    def bench_env(
        embodiment: str | None = typer.Option(None, help="Embodiment kind (default: the only one installed)."),
        option: list[str] = typer.Option([], "--option", "-o", help="Embodiment option key=value, e.g. image_size=64."),
        tasks: list[str] | None = typer.Option(None, "--tasks", help="Tasks or task groups (default: all)."),
        steps: int = typer.Option(200, help="Env steps timed per task, rendered and physics-only each."),
        expert_seeds: int = typer.Option(50, help="Seeds per task for the expert's success rate."),
        demos: int = typer.Option(3, help="Rendered demonstrations per task timed for demos/min."),
    ) -> None:
        """Env steps/s (rendered and physics-only), expert success, the replay and random references and
        demos/min, on one core."""
        from ravla.embodiment import resolve_tasks
        from ravla.spec import section_default

        pinned = pin_one_core()
        emb = _embodiment(embodiment, option)
        embodiment = embodiment or section_default("embodiment")["kind"]
        names = [t for arg in (tasks or []) for t in arg.split(",") if t] or list(emb.tasks())
        task_ids = resolve_tasks(emb, names, where="--tasks")
        spec = emb.spec()
        t0 = time.perf_counter()
        result = measure(emb, task_ids, steps=steps, expert_seeds=expert_seeds, demos=demos)
        result.update(
            embodiment=embodiment,
            options=option,
            cameras=list(spec.cameras),
            image_size=list(spec.image_size),
            control_hz=spec.control_hz,
            steps_per_task=steps,
            pinned=pinned,
            mujoco_gl=os.environ.get("MUJOCO_GL"),
            machine=platform.processor() or platform.machine(),
            seconds=round(time.perf_counter() - t0, 1),
        )
        h, w = spec.image_size
        table = Table(
            title=f"ravla bench env: {embodiment}, {len(spec.cameras)} cameras {h}x{w}, one core "
            f"({pinned}, MUJOCO_GL={result['mujoco_gl']})"
        )
        for col in (
            "task",
            "steps/s rendered (wall | cpu)",
            "steps/s physics (wall | cpu)",
            "expert success",
            "steps mean (min-max)",
            "replay success",
            "random success",
            "demos/min (wall | cpu)",
        ):
            table.add_column(col, justify="left" if col == "task" else "right")
        for r in result["tasks"]:
            table.add_row(
                r["task"],
                f"{r['steps_per_s_rendered']} | {r['steps_per_cpu_s_rendered']}",
                f"{r['steps_per_s_physics']} | {r['steps_per_cpu_s_physics']}",
                f"{r['expert_success']}/{r['expert_seeds']}",
                f"{r['mean_steps']} ({r['min_steps']}-{r['max_steps']})",
                f"{r['replay_success']}/{r['replay_trials']}",
                f"{r['random_success']}/{r['random_trials']}",
                f"{r['demos_per_min']} | {r['demos_per_cpu_min']}",
            )
        s = result["summary"]
        table.add_row(
            "[bold]all",
            f"{s['steps_per_s_rendered']} | {s['steps_per_cpu_s_rendered']}",
            f"{s['steps_per_s_physics']} | {s['steps_per_cpu_s_physics']}",
            f"min {s['expert_success_min']:.0%}",
            "",
            f"max {s['replay_success_max']:.0%}",
            f"max {s['random_success_max']:.0%}",
            f"{s['demos_per_min']} | {s['demos_per_cpu_min']}",
        )
        console = Console(width=150)
        console.print(table)
        typer.echo(json.dumps(result))
