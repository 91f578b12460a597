"""Shared fixtures: small real episodes and stores made by the tests themselves."""

from __future__ import annotations

import numpy as np
import pytest

from ravla.data.episode import Episode, EpisodeMeta


def make_episode(
    T: int = 24,
    *,
    task: str = "lift",
    seed: int = 0,
    image: int = 16,
    split: str = "train",
    cams: tuple[str, ...] = ("agentview", "wrist"),
) -> Episode:
    """A structured trajectory: a smooth reach then a lift, with images that move with it."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, T, dtype=np.float32)[:, None]
    action = np.concatenate(
        [
            np.sin(3 * t + rng.normal(0, 0.1)),
            np.cos(2 * t),
            t**2,
            np.zeros((T, 3)),
            (t > 0.5).astype(np.float32) * 2 - 1,
        ],
        axis=1,
    ).astype(np.float32)
    state = np.cumsum(action[:, :6], axis=0).astype(np.float32) * 0.05
    data = {"action": action, "state": state}
    for c, cam in enumerate(cams):
        img = np.zeros((T, image, image, 3), dtype=np.uint8)
        for k in range(T):
            x = int((k / T) * (image - 4))
            img[k, 2:6, x : x + 4, c] = 255
            img[k, image // 2 :, :, 2 - c] = 80 + seed % 100
        data[f"image.{cam}"] = img
    return Episode(data, EpisodeMeta(task=task, instruction=f"{task} the block", source="test", split=split, seed=seed))


@pytest.fixture
def episode_factory():
    return make_episode
