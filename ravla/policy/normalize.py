"""Normalisation of states and actions with the store's statistics (docs/stores.md).

Statistics come from ``store.manifest()["normalization"]``: ``{"state": {"mean", "std", "min",
"max"}, "action": {...}}``, computed on the train split by ``collect``. The model works in z-scored
units; a dimension with (near) zero spread keeps unit scale. Checkpoints carry the statistics and
loading one whose statistics differ from the store's is an error (``ravla.data.normalize.check_stats``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from ravla.errors import RavlaError

# A spread at or below this is a constant dimension: it keeps unit scale. collect floors the stored
# std at 1e-6, which float32 rounds to just under 1e-6; comparing against a threshold ten times
# larger keeps that rounding from scaling an off-training value of a constant dimension by 1e6.
MIN_STD = 1e-5


def read_stats(manifest: dict[str, Any], where: str = "store manifest") -> dict[str, dict[str, list[float]]]:
    stats = manifest.get("normalization")
    if not isinstance(stats, dict) or not all(k in stats for k in ("state", "action")):
        raise RavlaError("no normalisation statistics (run the collect stage first)", where=f"{where}: normalization")
    for part in ("state", "action"):
        for f in ("mean", "std"):
            if f not in stats[part]:
                raise RavlaError(f"normalisation statistics lack '{part}.{f}'", where=f"{where}: normalization")
    return stats


class Normalizer:
    """x ↦ (x − mean) / std per dimension, and back."""

    def __init__(self, stats: dict[str, Any]):
        self.mean = torch.as_tensor(np.asarray(stats["mean"], dtype=np.float32))
        std = torch.as_tensor(np.asarray(stats["std"], dtype=np.float32))
        self.std = torch.where(std <= MIN_STD, torch.ones_like(std), std)

    def __call__(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std

    def inverse(self, x: Tensor) -> Tensor:
        return x * self.std + self.mean
