"""One demonstration or rollout: time-aligned arrays plus metadata.

Array keys, each with time as its first axis (length T, one entry per control step; the
observation at step t is what the robot saw before taking action t):

    action          float32 (T, action_dim)
    state           float32 (T, state_dim)
    image.<camera>  uint8   (T, H, W, 3)

Other keys (e.g. ``joints``) are allowed; every key is stored under ``data/<key>``.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ravla.errors import RavlaError

IMAGE_PREFIX = "image."
SPLITS = ("train", "context", "eval", "other")


@dataclass
class EpisodeMeta:
    task: str
    instruction: str
    source: str  # the source kind that made it: "scripted", "libero-hdf5", "lerobot", "rollout", ...
    split: str = "train"  # one of SPLITS
    success: bool | None = True  # None: unknown (a LeRobot dataset records no success)
    seed: int | None = None
    sha256: str = ""  # of the episode's arrays; filled in by the store on append
    extra: dict[str, Any] = field(default_factory=dict)

    def dump(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def load(cls, d: dict[str, Any]) -> EpisodeMeta:
        return cls(**d)


@dataclass
class Episode:
    data: dict[str, np.ndarray]
    meta: EpisodeMeta

    def __len__(self) -> int:
        return int(self.data["action"].shape[0])

    @property
    def cameras(self) -> list[str]:
        return sorted(k[len(IMAGE_PREFIX) :] for k in self.data if k.startswith(IMAGE_PREFIX))

    def image(self, camera: str) -> np.ndarray:
        return self.data[IMAGE_PREFIX + camera]


def episode_hash(data: dict[str, np.ndarray]) -> str:
    """sha256 over every array's key, dtype, shape and bytes, in key order."""
    h = hashlib.sha256()
    for key in sorted(data):
        a = np.ascontiguousarray(data[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def check_episode(ep: Episode, *, where: str) -> None:
    """Refuse an episode a later stage would choke on: missing keys, ragged lengths, NaN/inf."""
    for key in ("action", "state"):
        if key not in ep.data:
            raise RavlaError(f"episode has no '{key}' array (keys: {', '.join(sorted(ep.data))})", where=where)
    T = len(ep)
    if T == 0:
        raise RavlaError("episode has no steps", where=where)
    for key, a in ep.data.items():
        if a.shape[0] != T:
            raise RavlaError(f"'{key}' has {a.shape[0]} steps but 'action' has {T}", where=where)
        if key.startswith(IMAGE_PREFIX):
            if a.dtype != np.uint8 or a.ndim != 4 or a.shape[-1] != 3:
                raise RavlaError(f"'{key}' must be uint8 (T, H, W, 3), got {a.dtype} {a.shape}", where=where)
        elif np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
            bad = int(np.argwhere(~np.isfinite(a.reshape(T, -1)))[0][0])
            raise RavlaError(f"'{key}' has NaN/inf at step {bad}", where=where)
    if ep.meta.split not in SPLITS:
        raise RavlaError(f"unknown split '{ep.meta.split}'; choices: {', '.join(SPLITS)}", where=where)
