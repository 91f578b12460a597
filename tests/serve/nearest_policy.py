"""A small numpy policy with the protocol of ravla.load_policy's Policy (infer, reset, metadata, add_episode).

NearestPolicy retrieves, by state, the nearest segment of a buffer it holds and answers that
segment's action chunk, so ``add_episode`` really changes what the next ``infer`` returns.
"""

from __future__ import annotations

import threading
import time

import numpy as np

STATE_DIM, ACTION_DIM, H, CAMS, SIZE = 13, 7, 4, ("front", "wrist"), (8, 8)


class NearestPolicy:
    def __init__(
        self,
        n_segments: int = 32,
        seed: int = 0,
        delay: float = 0.0,
        scale: float = 1.0,
        cameras: tuple[str, ...] = CAMS,
        image_size: tuple[int, int] = SIZE,
    ):
        rng = np.random.default_rng(seed)
        self.keys = rng.normal(size=(n_segments, STATE_DIM)).astype(np.float32)  # (N, S)
        self.chunks = (scale * rng.normal(size=(n_segments, H, ACTION_DIM))).astype(np.float32)  # (N, h, A)
        self.cameras, self.image_size = tuple(cameras), tuple(image_size)
        self.tasks = ["train-task"] * n_segments
        self.delay = delay
        self.resets = 0
        self.calls = 0
        self.lock = threading.Lock()

    def metadata(self) -> dict:
        return {
            "method": "nearest",
            "horizon": H,
            "action_dim": ACTION_DIM,
            "state_dim": STATE_DIM,
            "cameras": list(self.cameras),
            "image_size": list(self.image_size),
            "control_hz": 10.0,
            "action_names": [f"a{i}" for i in range(ACTION_DIM)],
            "state_names": [f"s{i}" for i in range(STATE_DIM)],
            "normalization": {
                "state": {"mean": [0.0] * STATE_DIM, "std": [1.0] * STATE_DIM},
                "action": {"mean": [0.0] * ACTION_DIM, "std": [1.0] * ACTION_DIM},
            },
            "spec_hash": "test",
            "buffer_segments": len(self.keys),
        }

    def reset(self) -> None:
        self.resets += 1

    def known_tasks(self) -> list[str]:
        return sorted(set(self.tasks))

    def infer(self, obs: dict) -> dict:
        with self.lock:  # the server must never call the model concurrently
            self.calls += 1
            if self.delay:
                time.sleep(self.delay)
            d = np.linalg.norm(self.keys - obs["state"][None], axis=1)
            i = int(np.argmin(d))
            return {
                "actions": self.chunks[i].copy(),
                "segment_ids": np.array([i], np.int64),
                "scores": np.array([-d[i]], np.float32),
                "segment_tasks": [self.tasks[i]],
                "distance": float(d[i]),
                "timing": {"total_s": 0.0},
            }

    def add_episode(self, episode) -> dict:
        a, s = episode.data["action"], episode.data["state"]
        T = len(a)
        rows = []
        for t in range(T):
            chunk = a[t : t + H]
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], H - len(chunk), 0)])
            self.keys = np.concatenate([self.keys, s[t : t + 1]])
            self.chunks = np.concatenate([self.chunks, chunk[None]])
            self.tasks.append(episode.meta.task)
            rows.append(len(self.keys) - 1)
        return {"segments_added": T, "rows": rows, "buffer_segments": len(self.keys)}


def observation(state=None, rng=None) -> dict:
    rng = rng or np.random.default_rng(1)
    return {
        "images": {c: rng.integers(0, 255, (*SIZE, 3), dtype=np.uint8) for c in CAMS},
        "state": (rng.normal(size=STATE_DIM) if state is None else state).astype(np.float32),
        "instruction": "stack the box",
    }
