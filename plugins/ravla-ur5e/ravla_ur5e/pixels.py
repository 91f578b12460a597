"""How many pixels of each camera a task's focus objects cover at the start of an episode.

    python -m ravla_ur5e.pixels --tasks throw-trash stack-box --image-size 96 --resize 64 --grid 4

A segmentation render (MuJoCo's, of the same cameras the policy sees) counts the pixels of each
focus body (``TaskDef.focus``: the objects a task instance is made of) at ``--image-size``, over
``--seeds`` task instances from seed 100000 (the evaluation seeds). The same count is then given at
the backbone's input size (``--resize``: the ``tiny`` backbone's ``resize``, area-scaled) and as a
share of one of its patch tokens (``--grid`` × ``--grid`` tokens per camera): what a backbone can
see of an object it must grasp. Output: one line per task, body and camera, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import mujoco
import numpy as np

from ravla_ur5e.embodiment import CAMERAS, UR5e
from ravla_ur5e.env import SimEnv
from ravla_ur5e.tasks import TASKS

EVAL_SEED = 100000  # the evaluate stage's first seed


def focus_pixels(env: SimEnv, bodies: list[str] | tuple[str, ...], camera: str) -> dict[str, int]:
    """Pixels of each of ``bodies`` (and its descendants) in one segmentation render of ``camera``."""
    r = mujoco.Renderer(env.model, env.image_size, env.image_size)
    try:
        r.enable_segmentation_rendering()
        r.update_scene(env.data, camera=camera)
        seg = r.render()
    finally:
        r.close()
    geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
    return {b: int(np.isin(geom, sorted(env.geoms_of(b))).sum()) for b in bodies}


def measure(tasks: list[str], image_size: int, resize: int, grid: int, seeds: int) -> list[dict[str, Any]]:
    rows = []
    scale = (resize / image_size) ** 2  # area ratio of the backbone's input to the render
    token = (resize / grid) ** 2  # pixels of one patch token at the backbone's input
    emb = UR5e(UR5e.Options(image_size=image_size, cameras=list(CAMERAS)))  # the twin as evaluate makes it
    for task in tasks:
        counts: dict[tuple[str, str], list[int]] = {(b, c): [] for b in TASKS[task].focus for c in CAMERAS}
        for seed in range(EVAL_SEED, EVAL_SEED + seeds):
            env = emb.make_env(task, seed)
            assert isinstance(env, SimEnv)
            try:
                env.reset()
                for cam in CAMERAS:
                    for body, n in focus_pixels(env, TASKS[task].focus, cam).items():
                        counts[body, cam].append(n)
            finally:
                env.close()
        for (body, cam), c in counts.items():
            mean = float(np.mean(c))
            rows.append(
                {
                    "task": task,
                    "body": body,
                    "camera": cam,
                    "pixels": mean,
                    "pixels_min": int(min(c)),
                    "pixels_max": int(max(c)),
                    "pixels_at_resize": round(mean * scale, 1),
                    "token_share": round(mean * scale / token, 4),
                }
            )
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m ravla_ur5e.pixels", description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(TASKS), help="task ids (default: every task)")
    p.add_argument("--image-size", type=int, default=96, help="the embodiment's image_size")
    p.add_argument("--resize", type=int, default=64, help="the backbone's input size (tiny: resize)")
    p.add_argument("--grid", type=int, default=4, help="patch tokens per side per camera (tiny: grid)")
    p.add_argument("--seeds", type=int, default=10, help="task instances per task, from seed 100000")
    a = p.parse_args(argv)
    unknown = [t for t in a.tasks if t not in TASKS]
    if unknown:
        p.exit(2, f"error: unknown task(s) {', '.join(unknown)}; tasks: {', '.join(TASKS)}\n")
    rows = measure(a.tasks, a.image_size, a.resize, a.grid, a.seeds)
    print(f"image {a.image_size} px, backbone input {a.resize} px, {a.grid}x{a.grid} tokens per camera")
    for r in rows:
        print(
            f"{r['task']:14s} {r['body']:12s} {r['camera']:10s} {r['pixels']:7.1f} px "
            f"({r['pixels_min']}-{r['pixels_max']}), {r['pixels_at_resize']:6.1f} px at {a.resize}, "
            f"{r['token_share']:.1%} of a token"
        )
    print(json.dumps({"image_size": a.image_size, "resize": a.resize, "grid": a.grid, "seeds": a.seeds, "rows": rows}))


if __name__ == "__main__":
    main()
