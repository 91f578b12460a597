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


class TrainingRecord:
    """What :func:`training_record` saw: every ``efficientnet-lite0`` backbone built (``built``),
    its weights as built (``initial``), and the parameter ids given to each AdamW (``optimised``)."""

    def __init__(self) -> None:
        self.built: list = []
        self.initial: list[dict] = []
        self.optimised: list[set[int]] = []
        self.alive: list = []  # every parameter recorded stays alive, so no id is reused


@pytest.fixture
def training_record(monkeypatch):
    """Record the efficientnet-lite0 backbones built and the parameters each optimiser trains."""
    import torch

    from ravla.backbones.efficientnet import EfficientNetBackbone

    record = TrainingRecord()
    init = EfficientNetBackbone.__init__

    def recording_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        record.built.append(self)
        record.initial.append({k: v.clone() for k, v in self.state_dict().items()})

    class Recording(torch.optim.AdamW):
        def __init__(self, params, *args, **kwargs):
            params = list(params)
            record.optimised.append({id(p) for p in params})
            record.alive.extend(params)
            super().__init__(params, *args, **kwargs)

    monkeypatch.setattr(EfficientNetBackbone, "__init__", recording_init)
    monkeypatch.setattr(torch.optim, "AdamW", Recording)
    return record
