"""First frames of every task from both cameras, and strips of the paper tasks' demonstrations, as
PNGs for the docs.

    python -m ravla_ur5e.snapshots docs/img/ur5e [--size 256] [--seed 0]

Writes ``<task>.png`` (third-person and wrist view side by side) per task, ``tasks.png``, a
contact sheet of all of them, and ``<task>-strip.png`` per paper task: the expert's demonstration
at its first, middle and last step (third-person view above, wrist view below, step numbers on).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

log = logging.getLogger(__name__)


def first_frames(size: int, seed: int) -> dict[str, np.ndarray]:
    """Per task: uint8 (size, 2 * size, 3), agentview | wrist, at reset."""
    from ravla_ur5e.embodiment import UR5e

    emb = UR5e(UR5e.Options(image_size=size))
    out = {}
    for task in emb.tasks():
        env = emb.make_env(task, seed)
        try:
            obs = env.reset()
            out[task] = np.concatenate([obs["images"]["agentview"], obs["images"]["wrist"]], axis=1)
        finally:
            env.close()
    return out


def strip(task: str, size: int, seed: int) -> np.ndarray:
    """uint8 (2 * size, 3 * size, 3): the expert's episode at its first, middle and last step."""
    from ravla_ur5e.embodiment import UR5e

    emb = UR5e(UR5e.Options(image_size=size))
    env = emb.make_env(task, seed)
    try:
        obs = env.reset()
        expert = emb.expert(env)
        frames = [obs["images"]]
        for _ in range(env.task.max_steps):
            obs = env.step(expert.act(obs))
            frames.append(obs["images"])
            if env.success():
                break
    finally:
        env.close()
    picked = (0, len(frames) // 2, len(frames) - 1)
    columns = []
    for t in picked:
        col = Image.fromarray(np.concatenate([frames[t]["agentview"], frames[t]["wrist"]], axis=0))
        ImageDraw.Draw(col).text((4, 2), f"step {t} / {len(frames) - 1}", fill=(0, 0, 0))
        columns.append(np.asarray(col))
    return np.concatenate(columns, axis=1)


def write(folder: Path, size: int = 256, seed: int = 0) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    frames = first_frames(size, seed)
    paths = []
    tiles = []
    for task, img in frames.items():
        p = folder / f"{task}.png"
        Image.fromarray(img).save(p)
        paths.append(p)
        tile = Image.fromarray(img).resize((img.shape[1] // 2, img.shape[0] // 2))
        ImageDraw.Draw(tile).text((4, 2), task, fill=(0, 0, 0))
        tiles.append(tile)
    cols = 3
    w, h = tiles[0].size
    sheet = Image.new("RGB", (cols * w, -(-len(tiles) // cols) * h), "white")
    for i, t in enumerate(tiles):
        sheet.paste(t, ((i % cols) * w, (i // cols) * h))
    p = folder / "tasks.png"
    sheet.save(p)
    paths.append(p)
    from ravla_ur5e.tasks import PAPER_FOUR

    for task in PAPER_FOUR:
        p = folder / f"{task}-strip.png"
        Image.fromarray(strip(task, size, seed)).save(p)
        paths.append(p)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--size", type=int, default=256, help="square image size per camera")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for p in write(args.folder, args.size, args.seed):
        print(p)  # a command-line tool: the written paths are its output


if __name__ == "__main__":
    main()
