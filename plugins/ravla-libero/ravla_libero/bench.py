"""``ravla bench libero``: expert success per task on upstream's init states, and how fast LIBERO runs.

- Expert success: for every task of the chosen suites, the scripted expert on upstream's first
  ``--inits`` fixed init states (eval seeds), physics only (rendering does not change physics);
  per task successes and mean steps of the successful episodes; per suite the average.
- Speed, on one task per suite: physics-only and rendered control steps/s (both cameras at
  ``--image-size``), "blind" (a rendering env stepped with ``step_blind``, as evaluation steps
  inside a chunk), rendered without and with robosuite's 4x MSAA buffer (``multisampling``) and
  with reflections (``no_reflections=False``), env build and
  reset times, and demonstrations per hour = successful rendered demos per wall hour, building and
  resetting included, estimated from those timings and the measured success rate.

Pinned to one core, llvmpipe on one thread. Output: rich tables, then one JSON line.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import typer

from ravla.bench.env import pin_one_core
from ravla.embodiment import SEED_BASE

SPEED_TASKS = {  # one per suite; libero_goal's is a kitchen scene (reflective materials)
    "libero_spatial": (
        "libero_spatial.pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"
    ),
    "libero_object": "libero_object.pick_up_the_alphabet_soup_and_place_it_in_the_basket",
    "libero_goal": "libero_goal.put_the_bowl_on_the_plate",
    "libero_10": "libero_10.KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
}


def expert_success(emb: Any, task: str, inits: int) -> dict[str, Any]:
    ok, steps = 0, []
    t0 = time.perf_counter()
    for i in range(inits):
        env = emb.make_env(task, SEED_BASE["eval"] + i, render=False)
        try:
            obs = env.reset()
            expert = emb.expert(env)
            for n in range(1, env.task.max_steps + 1):
                obs = env.step(expert.act(obs))
                if env.success():
                    ok += 1
                    steps.append(n)
                    break
        finally:
            env.close()
    return {
        "task": task,
        "success": ok,
        "inits": inits,
        "mean_steps": round(float(np.mean(steps)), 1) if steps else None,
        "seconds": round(time.perf_counter() - t0, 1),
    }


_WORKER_EMB: Any = None


def _expert_success_in_worker(job: tuple[str, int]) -> dict[str, Any]:
    """One task's expert success in a worker process (one physics-only embodiment per process)."""
    global _WORKER_EMB
    if _WORKER_EMB is None:
        from ravla_libero.embodiment import Libero

        _WORKER_EMB = Libero(Libero.Options(render=False, keep_envs=1))
    return expert_success(_WORKER_EMB, *job)


def expert_rows(tasks: list[str], inits: int, workers: int) -> Iterator[dict[str, Any]]:
    """Each task's expert success, in ``tasks`` order, from ``workers`` processes."""
    global _WORKER_EMB
    if workers <= 1:
        try:
            for task in tasks:
                yield _expert_success_in_worker((task, inits))
        finally:
            if _WORKER_EMB is not None:
                _WORKER_EMB.close()
                _WORKER_EMB = None
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        yield from pool.map(_expert_success_in_worker, [(t, inits) for t in tasks])


def speed(task: str, *, image_size: int, steps: int) -> dict[str, Any]:
    from ravla_libero.embodiment import Libero

    out: dict[str, Any] = {"task": task}
    for label, opts in (
        ("physics", dict(render=False)),
        ("blind", dict(image_size=image_size)),
        ("rendered", dict(image_size=image_size, no_reflections=True)),
        ("rendered_msaa", dict(image_size=image_size, no_reflections=True, multisampling=True)),
        ("rendered_reflections", dict(image_size=image_size, no_reflections=False)),
    ):
        emb = Libero(Libero.Options(keep_envs=1, **opts))
        t0 = time.perf_counter()
        env = emb.make_env(task, SEED_BASE["eval"])
        t1 = time.perf_counter()
        obs = env.reset()
        t2 = time.perf_counter()
        expert = emb.expert(env)
        spent = 0.0
        for _ in range(steps):
            a = expert.act(obs)
            t = time.perf_counter()
            if label == "blind":  # a rendering env stepped as evaluation does inside a chunk
                env.step_blind(a)
            else:
                obs = env.step(a)
            spent += time.perf_counter() - t
        env.close()
        out[f"{label}_steps_per_s"] = round(steps / spent, 2)
        out[f"{label}_build_s"] = round(t1 - t0, 2)
        out[f"{label}_reset_s"] = round(t2 - t1, 2)
        emb.close()
    return out


def register(app: typer.Typer) -> None:
    @app.command("libero")
    def bench_libero(
        suites: list[str] | None = typer.Option(None, "--suites", help="Suites (default: the four)."),
        inits: int = typer.Option(20, help="Upstream init states per task for the expert's success."),
        image_size: int = typer.Option(128, help="Camera size for the rendered timings."),
        steps: int = typer.Option(60, help="Control steps timed per speed measurement."),
        skip_speed: bool = typer.Option(False, help="Only the expert success table."),
        skip_experts: bool = typer.Option(False, help="Only the speed table."),
        pin: bool = typer.Option(True, help="Pin to one core (for per-core speed figures)."),
        workers: int = typer.Option(
            1,
            min=1,
            help="Processes for the expert success (one task each at a time; "
            "speed figures are still taken in this process).",
        ),
    ) -> None:
        """Scripted-expert success per LIBERO task (upstream init states) and steps/s, demos/hour."""
        from rich.console import Console
        from rich.table import Table

        from ravla_libero.embodiment import Libero
        from ravla_libero.suites import SUITES

        pinned = pin_one_core() if pin else "unpinned"
        names = [s for arg in (suites or []) for s in arg.split(",") if s] or list(SUITES)
        console = Console()
        result: dict[str, Any] = {
            "pinned": pinned,
            "mujoco_gl": os.environ.get("MUJOCO_GL", "egl"),
            "machine": platform.processor() or platform.machine(),
            "inits": inits,
        }
        t_start = time.perf_counter()
        if not skip_experts:
            groups = Libero(Libero.Options(render=False)).groups()
            rows, per_suite = [], {}
            for suite in names:
                table = Table(title=f"{suite}: scripted expert on upstream init states 0..{inits - 1}")
                for col in ("task", "success", "mean steps", "s"):
                    table.add_column(col, justify="left" if col == "task" else "right")
                suite_rows = []
                for r in expert_rows(groups[suite], inits, workers):
                    task = r["task"]
                    suite_rows.append(r)
                    console.print(f"{task}: {r['success']}/{r['inits']} in {r['seconds']} s", highlight=False)
                    table.add_row(
                        task.split(".", 1)[1], f"{r['success']}/{r['inits']}", str(r["mean_steps"]), str(r["seconds"])
                    )
                rate = float(np.mean([r["success"] / r["inits"] for r in suite_rows]))
                per_suite[suite] = round(rate, 3)
                table.add_row("[bold]suite average", f"{rate:.0%}", "", "")
                console.print(table)
                rows += suite_rows
            result.update(experts=rows, suite_success=per_suite)
        if not skip_speed:
            table = Table(title=f"LIBERO speed, one core ({pinned}), two cameras {image_size}x{image_size}")
            for col in (
                "task",
                "physics steps/s",
                "blind steps/s",
                "rendered steps/s",
                "rendered, 4x MSAA",
                "rendered, reflections",
                "build s",
                "reset s",
                "demos/hour",
            ):
                table.add_column(col, justify="left" if col == "task" else "right")
            rates = {r["task"]: r["success"] / r["inits"] for r in result.get("experts", [])}
            means = {r["task"]: r["mean_steps"] for r in result.get("experts", [])}
            speeds = []
            for suite in names:
                task = SPEED_TASKS[suite]
                r = speed(task, image_size=image_size, steps=steps)
                # one demo: settle steps + the expert's mean episode (rendered) + a reset; kept with p(success)
                ep = (means.get(task) or 200) + 10
                per_demo = ep / r["rendered_steps_per_s"] + r["rendered_reset_s"]
                r["demos_per_hour"] = round(3600 / per_demo * rates.get(task, 1.0), 1)
                speeds.append(r)
                table.add_row(
                    task.split(".", 1)[1][:40],
                    str(r["physics_steps_per_s"]),
                    str(r["blind_steps_per_s"]),
                    str(r["rendered_steps_per_s"]),
                    str(r["rendered_msaa_steps_per_s"]),
                    str(r["rendered_reflections_steps_per_s"]),
                    str(r["rendered_build_s"]),
                    str(r["rendered_reset_s"]),
                    str(r["demos_per_hour"]),
                )
            console.print(table)
            result["speed"] = speeds
        result["seconds"] = round(time.perf_counter() - t_start, 1)
        typer.echo(json.dumps(result))


def main() -> None:
    """``python -m ravla_libero.bench ...``: the same command without the ravla CLI."""
    app = typer.Typer(add_completion=False)
    register(app)

    @app.callback()
    def _root() -> None:  # keeps "libero" a subcommand, as under `ravla bench`
        pass

    app()


if __name__ == "__main__":
    main()
