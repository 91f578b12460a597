"""A point reacher: the smallest embodiment the whole compose runs on, in seconds.

Not a plugin (no entry point declares it): the conformance kit hands it to ``compose`` in-process.
A point (x, y) with a gripper moves by (dx, dy) per step towards its task's corner; every seed
jitters the start, the target and the speed, so two demonstrations of a task differ in timing and
DTW has warping to find. Two cameras of 16×16 pixels: ``top`` draws the point and the target,
``wrist`` is coloured by the gripper and the distance left.
"""

from __future__ import annotations

import numpy as np

from ravla.embodiment import EmbodimentSpec, Observation, TaskInfo
from ravla.registry import Options

SIZE = 16
TARGETS = {
    "reach-left": ((-0.6, 0.5), "move to the left corner"),
    "reach-right": ((0.6, 0.5), "move to the right corner"),
    "reach-down": ((0.0, -0.6), "move down to the edge"),
    "reach-up": ((0.0, 0.7), "move up to the top"),
}
MAX_STEPS = 48


class ToyEnv:
    def __init__(self, task: TaskInfo, seed: int, render: bool = True):
        self.task, self.seed, self.render = task, seed, render
        rng = np.random.default_rng(seed)
        self.start = rng.uniform(-0.15, 0.15, 2).astype(np.float32)
        self.target = (np.array(TARGETS[task.id][0]) + rng.normal(0, 0.04, 2)).astype(np.float32)
        self.speed = float(rng.uniform(0.045, 0.07))
        self.p, self.grip = self.start.copy(), 0.0

    def _pixel(self, xy: np.ndarray) -> tuple[int, int]:
        i, j = np.clip((xy + 1) / 2 * (SIZE - 1), 0, SIZE - 1).astype(int)
        return int(SIZE - 1 - j), int(i)

    def _obs(self) -> Observation:
        images = {}
        if self.render:
            top = np.full((SIZE, SIZE, 3), 30, np.uint8)
            top[self._pixel(self.target)] = (0, 220, 0)
            r, c = self._pixel(self.p)
            top[max(0, r - 1) : r + 2, max(0, c - 1) : c + 2, 0] = 255
            wrist = np.zeros((SIZE, SIZE, 3), np.uint8)
            wrist[..., 0] = int(255 * self.grip)
            wrist[..., 1] = int(np.clip(255 * (1 - np.linalg.norm(self.target - self.p)), 0, 255))
            images = {"top": top, "wrist": wrist}
        return {
            "images": images,
            "state": np.array([*self.p, self.grip], np.float32),
            "instruction": self.task.instruction,
        }

    def reset(self) -> Observation:
        self.p, self.grip = self.start.copy(), 0.0
        return self._obs()

    def step(self, action: np.ndarray) -> Observation:
        a = np.asarray(action, dtype=np.float32)
        self.p = np.clip(self.p + np.clip(a[:2], -0.1, 0.1), -1, 1).astype(np.float32)
        self.grip = float(np.clip(a[2], 0, 1))
        return self._obs()

    def distance(self) -> float:
        return float(np.linalg.norm(self.target - self.p))

    def success(self) -> bool:
        return self.distance() < 0.05 and self.grip > 0.5

    def subgoal(self) -> bool:
        return self.distance() < 0.3

    def close(self) -> None:
        pass


class ToyExpert:
    def __init__(self, env: ToyEnv):
        self.env = env

    def act(self, obs: Observation) -> np.ndarray:
        d = self.env.target - np.asarray(obs["state"][:2])
        n = float(np.linalg.norm(d))
        step = d if n < self.env.speed else d / n * self.env.speed
        return np.array([*step, 1.0 if n < 0.1 else 0.0], np.float32)


class ToyEmbodiment:
    """Four reaching tasks; groups ``toy-all`` and ``toy-side``."""

    class Options(Options):
        pass

    def __init__(self, options: ToyEmbodiment.Options | None = None, **_: object):
        self.options = options or ToyEmbodiment.Options()

    def spec(self) -> EmbodimentSpec:
        return EmbodimentSpec(("dx", "dy", "grip"), ("x", "y", "grip"), ("top", "wrist"), (SIZE, SIZE), 10.0)

    def tasks(self) -> dict[str, TaskInfo]:
        return {t: TaskInfo(t, text, MAX_STEPS, "approach") for t, (_, text) in TARGETS.items()}

    def groups(self) -> dict[str, list[str]]:
        return {"toy-all": list(TARGETS), "toy-side": ["reach-left", "reach-right"]}

    def make_env(self, task: str, seed: int, *, render: bool = True) -> ToyEnv:
        return ToyEnv(self.tasks()[task], seed, render)

    def expert(self, env: ToyEnv) -> ToyExpert:
        return ToyExpert(env)
