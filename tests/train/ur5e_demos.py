"""Real scripted demonstrations from the UR5e MuJoCo twin (plugins/ravla-ur5e), for the stage tests.

Written here rather than through the ``collect`` stage so the tests control exactly what enters the
store: a few successful demonstrations per task, train-split seeds from ``SEED_BASE["train"]``,
context-split seeds from ``SEED_BASE["context"]``.
"""

from __future__ import annotations

import os

import numpy as np

from ravla.data.episode import Episode, EpisodeMeta
from ravla.embodiment import SEED_BASE
from ravla.registry import registry

os.environ.setdefault("MUJOCO_GL", "egl")


def embodiment(image_size: int = 48):
    cls = registry().get("embodiments", "ur5e")
    return cls(cls.Options(image_size=image_size))


def demo(emb, task: str, seed: int, split: str) -> Episode | None:
    env = emb.make_env(task, seed, render=True)
    try:
        expert = emb.expert(env)
        obs = env.reset()
        acts, states, imgs = [], [], {c: [] for c in obs["images"]}
        for _ in range(env.task.max_steps):
            a = np.asarray(expert.act(obs), dtype=np.float32)
            acts.append(a)
            states.append(np.asarray(obs["state"], dtype=np.float32))
            for c, im in obs["images"].items():
                imgs[c].append(np.asarray(im, dtype=np.uint8))
            obs = env.step(a)
            if env.success():
                break
        if not env.success():
            return None
        data = {
            "action": np.stack(acts),
            "state": np.stack(states),
            **{f"image.{c}": np.stack(v) for c, v in imgs.items()},
        }
        return Episode(
            data, EpisodeMeta(task=task, instruction=env.task.instruction, source="scripted", split=split, seed=seed)
        )
    finally:
        env.close()


def make_store(emb, train_tasks: list[str], held_out: list[str], demos: int = 3, context_demos: int = 2):
    from ravla.data.normalize import compute_stats
    from ravla.store.memory import MemoryStore

    store = MemoryStore(MemoryStore.Options())
    for split, tasks, n in (("train", train_tasks, demos), ("context", held_out, context_demos)):
        for task in tasks:
            got, seed = 0, SEED_BASE[split]
            while got < n and seed < SEED_BASE[split] + 4 * n:
                ep = demo(emb, task, seed, split)
                seed += 1
                if ep is not None:
                    store.episodes.append(ep)
                    got += 1
    store.update_manifest(normalization=compute_stats(store.episodes, store.episodes.select(split="train")))
    return store
