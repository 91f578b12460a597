"""A point-mass embodiment that follows ravla.embodiment's protocols, for fast unit tests of the
evaluation loop where the MuJoCo twin would cost seconds per rollout."""

from __future__ import annotations

import numpy as np

from ravla.embodiment import EmbodimentSpec, TaskInfo

TARGETS = {"reach-left": (-0.5, 0.3), "reach-right": (0.5, 0.3), "reach-down": (0.0, -0.5)}


class ToyEnv:
    def __init__(self, task: TaskInfo, seed: int, render: bool = True):
        self.task = task
        self.seed = seed
        self.render = render
        self.target = np.array(TARGETS[task.id], dtype=np.float32)
        self.p = np.zeros(2, dtype=np.float32)
        self.gripper = 0.0
        self.steps = 0

    def _obs(self):
        img = np.zeros((12, 12, 3), dtype=np.uint8)
        i, j = (np.clip((self.p + 1) / 2 * 11, 0, 11)).astype(int)
        img[j, i] = 255
        ti, tj = (np.clip((self.target + 1) / 2 * 11, 0, 11)).astype(int)
        img[tj, ti, 0] = 200
        return {
            "images": {"top": img, "wrist": img[::-1].copy()} if self.render else {},
            "state": np.array([*self.p, self.gripper], dtype=np.float32),
            "instruction": self.task.instruction,
        }

    def reset(self):
        rng = np.random.default_rng(self.seed)
        self.p = rng.uniform(-0.2, 0.2, 2).astype(np.float32)
        self.steps = 0
        return self._obs()

    def step(self, action):
        a = np.asarray(action, dtype=np.float32)
        self.p = np.clip(self.p + np.clip(a[:2], -0.05, 0.05), -1, 1)
        self.gripper = float(a[2])
        self.steps += 1
        return self._obs()

    def dist(self):
        return float(np.linalg.norm(self.p - self.target))

    def success(self):
        return self.dist() < 0.04

    def subgoal(self):
        return self.dist() < 0.3

    def close(self):
        pass


class ToyExpert:
    def __init__(self, env: ToyEnv):
        self.env = env

    def act(self, obs):
        d = self.env.target - self.env.p
        # seeds ≡ 3 (mod 4) get a clumsy expert that never closes the last few centimetres
        if self.env.seed % 4 == 3 and np.linalg.norm(d) < 0.1:
            return np.array([0.0, 0.0, 1.0], dtype=np.float32)
        return np.array([*np.clip(d, -0.05, 0.05), 1.0], dtype=np.float32)


class ToyEmbodiment:
    def spec(self):
        return EmbodimentSpec(
            ("dx", "dy", "grip"),
            ("x", "y", "grip"),
            ("top", "wrist"),
            (12, 12),
            10.0,
            action_range=((-0.05, 0.05), (-0.05, 0.05), (-1.0, 1.0)),
            binary_actions=(2,),
        )

    def tasks(self):
        return {t: TaskInfo(t, f"move to the {t.split('-')[1]}", 40, "approach") for t in TARGETS}

    def groups(self):
        return {"toy-all": list(TARGETS), "toy-side": ["reach-left", "reach-right"]}

    def make_env(self, task, seed, *, render=True):
        return ToyEnv(self.tasks()[task], seed, render)

    def expert(self, env):
        return ToyExpert(env)
