"""Normalisation statistics of states and actions, computed once from the train episodes.

They live in the store manifest (``normalization``) and travel with every checkpoint; a policy
whose statistics differ from its store's is refused when loaded (mismatched normalisation is a
common silent failure of policies shared without their statistics).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ravla.errors import RavlaError

KEYS = ("state", "action")


class Episodes(Protocol):
    """What the statistics read of an episode store (``ravla.store.base.EpisodeStore`` is one; the
    data layer names no store)."""

    @property
    def episode_ends(self) -> np.ndarray: ...

    def read(self, key: str, frames: np.ndarray) -> np.ndarray: ...


def compute_stats(episodes: Episodes, indices: list[int]) -> dict[str, dict[str, list[float]]]:
    """Per-dimension mean, std, min, max of ``state`` and ``action`` over the given episodes."""
    if not indices:
        raise RavlaError("no train episodes to compute normalisation statistics from", where="tasks.train")
    ends = episodes.episode_ends
    frames = np.concatenate([np.arange(0 if i == 0 else ends[i - 1], ends[i]) for i in indices])
    out = {}
    for key in KEYS:
        x = episodes.read(key, frames).astype(np.float64)
        out[key] = {
            "mean": x.mean(0).tolist(),
            "std": np.maximum(x.std(0), 1e-6).tolist(),
            "min": x.min(0).tolist(),
            "max": x.max(0).tolist(),
        }
    return out


def check_stats(expected: dict[str, Any], found: dict[str, Any], *, where: str) -> None:
    """A mismatch between a checkpoint's statistics and its store's is an error, not a warning."""
    for key in KEYS:
        a, b = expected.get(key), found.get(key)
        if a is None or b is None:
            raise RavlaError(f"normalisation statistics for '{key}' missing", where=where)
        for stat in ("mean", "std"):
            if len(a[stat]) != len(b[stat]) or not np.allclose(a[stat], b[stat], rtol=1e-5, atol=1e-7):
                raise RavlaError(
                    f"normalisation '{key}.{stat}' of the checkpoint differs from the store's; "
                    "the policy was trained on other data — re-run fit-policy (ravla compose --force fit-policy)",
                    where=where,
                )
