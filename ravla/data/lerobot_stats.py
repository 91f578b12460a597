"""A LeRobot dataset's statistics, computed as lerobot computes them (``lerobot.datasets.compute_stats``).

Policies trained with lerobot normalise with these numbers (mean/std, min/max, or the quantiles
q01 … q99 of quantile-normalised policies such as π0), so an export writes what lerobot itself
would have written for the same frames, not an exact statistic of the data:

- **per episode** (``compute_episode_stats``): every feature but strings, over that episode's
  frames. Numbers: per dimension, mean and std (from the mean and the mean of squares), min, max,
  and quantiles from a 5000-bin histogram between the episode's min and max, interpolated within
  the bin; ``count`` is the episode's frame count. Images: a sample of the episode's frames (all of
  them below 100 frames, ``max(100, T**0.75)`` evenly spaced above), each subsampled to about 150
  pixels a side when one side is 300 or more, statistics per channel over the sample's pixels,
  divided by 255 and shaped (3, 1, 1); ``count`` is the number of frames sampled, not of pixels.
  Values are promoted to at least float32 first and the moments summed in that type, as lerobot 0.6
  does, so an image's mean is lerobot 0.6's (about 0.5 % from the exact mean of 96×96 frames); 0.4
  averaged uint8 pixels exactly but squared them in uint8, which wraps: its image std is wrong.
- **the dataset** (``aggregate_stats``, applied episode after episode as lerobot's writer does):
  count the sum, mean the count-weighted mean, std from the weighted variances and the spread of
  the means, min and max the extremes, and each quantile the count-weighted mean of the episodes'
  quantiles (an approximation lerobot makes: not the quantile of all frames).

The per-episode statistics go into ``meta/episodes`` as ``stats/<feature>/<stat>`` columns, the
aggregate into ``meta/stats.json``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_BINS = 5000  # lerobot's RunningQuantileStats default
STAT_NAMES = ("min", "max", "mean", "std", "count", *(f"q{int(q * 100):02d}" for q in QUANTILES))

Stats = dict[str, np.ndarray]


def sample_indices(n: int, min_samples: int = 100, max_samples: int = 10_000, power: float = 0.75) -> list[int]:
    """The frames of an ``n``-frame episode whose images enter its statistics (lerobot's heuristic)."""
    lo = min(n, min_samples)
    k = max(lo, min(int(n**power), max_samples))
    return np.round(np.linspace(0, n - 1, k)).astype(int).tolist()


def _downsample(img: np.ndarray, target: int = 150, threshold: int = 300) -> np.ndarray:
    """(C, H, W): every k-th pixel where a side is ``threshold`` or more, k = longer side // ``target``."""
    _, h, w = img.shape
    if max(w, h) < threshold:
        return img
    k = int(w / target) if w > h else int(h / target)
    return img[:, ::k, ::k]


def sample_images(frames: np.ndarray) -> np.ndarray:
    """uint8 (T, H, W, C) → the sampled, subsampled frames, channel first (n, C, h, w)."""
    return np.stack([_downsample(np.transpose(frames[i], (2, 0, 1))) for i in sample_indices(len(frames))])


def _quantile(hist: np.ndarray, edges: np.ndarray, target: float) -> Any:
    cumsum = np.cumsum(hist)
    idx = int(np.searchsorted(cumsum, target))
    if idx == 0:
        return edges[0]
    if idx >= len(cumsum):
        return edges[-1]
    before = cumsum[idx - 1]
    in_bin = cumsum[idx] - before
    if in_bin == 0:
        return edges[idx]
    return edges[idx] + (target - before) / in_bin * (edges[idx + 1] - edges[idx])


def _batch_stats(batch: np.ndarray) -> Stats:
    """(N, D) → per-column statistics, as lerobot's RunningQuantileStats after one update."""
    batch = batch.astype(np.result_type(batch.dtype, np.float32), copy=False)
    n, d = batch.shape
    mean = np.mean(batch, axis=0)
    mean_sq = np.mean(batch**2, axis=0)
    lo, hi = np.min(batch, axis=0), np.max(batch, axis=0)
    hists, edges = [], []
    for i in range(d):
        e = np.linspace(lo[i] - 1e-10, hi[i] + 1e-10, QUANTILE_BINS + 1)
        hists.append(np.histogram(batch[:, i], bins=e)[0].astype(np.float64))
        edges.append(e)
    out: Stats = {
        "min": lo.copy(),
        "max": hi.copy(),
        "mean": mean.copy(),
        "std": np.sqrt(np.maximum(0, mean_sq - mean**2)),
        "count": np.array([n]),
    }
    for q, key in zip(QUANTILES, STAT_NAMES[5:], strict=True):
        out[key] = np.array([_quantile(h, e, q * n) for h, e in zip(hists, edges, strict=True)])
    return out


def feature_stats(array: np.ndarray, *, image: bool) -> Stats:
    """One feature of one episode: ``array`` (T, D) or (T,) numbers, or (n, C, h, w) sampled images."""
    if image:
        b, c = array.shape[:2]
        flat, count = array.transpose(0, 2, 3, 1).reshape(-1, c), b
    else:
        flat, count = (array.reshape(-1, 1) if array.ndim == 1 else array), array.shape[0]
    if flat.shape[0] < 2:  # too few values for a histogram: the quantiles are the mean
        s: Stats = {
            "min": np.min(flat, axis=0),
            "max": np.max(flat, axis=0),
            "mean": np.mean(flat, axis=0),
            "std": np.std(flat, axis=0),
        }
        s.update({k: s["mean"].copy() for k in STAT_NAMES[5:]})
    else:
        s = _batch_stats(flat)
    s["count"] = np.array([count])
    if image:  # (C,) → (1, C, 1, 1) → / 255 → (C, 1, 1)
        return {k: v if k == "count" else np.squeeze(v.reshape(1, -1, 1, 1) / 255.0, axis=0) for k, v in s.items()}
    if array.ndim == 1:
        return {k: v if k == "count" else v.reshape(1) for k, v in s.items()}
    return s


def episode_stats(data: Mapping[str, np.ndarray], image_keys: Iterable[str]) -> dict[str, Stats]:
    """Every feature of one episode; ``image_keys`` name the (T, H, W, C) uint8 frame stacks."""
    images = set(image_keys)
    return {
        key: feature_stats(sample_images(a), image=True) if key in images else feature_stats(a, image=False)
        for key, a in data.items()
    }


def _aggregate_feature(stats: list[Stats]) -> Stats:
    means = np.stack([s["mean"] for s in stats])
    variances = np.stack([s["std"] ** 2 for s in stats])
    counts = np.stack([s["count"] for s in stats])
    total = counts.sum(axis=0)
    while counts.ndim < means.ndim:
        counts = np.expand_dims(counts, axis=-1)
    mean = (means * counts).sum(axis=0) / total
    variance = ((variances + (means - mean) ** 2) * counts).sum(axis=0) / total
    out: Stats = {
        "min": np.min(np.stack([s["min"] for s in stats]), axis=0),
        "max": np.max(np.stack([s["max"] for s in stats]), axis=0),
        "mean": mean,
        "std": np.sqrt(variance),
        "count": total,
    }
    for key in STAT_NAMES[5:]:
        if all(key in s for s in stats):
            out[key] = (np.stack([s[key] for s in stats]) * counts).sum(axis=0) / total
    return out


def aggregate(stats: list[dict[str, Stats]]) -> dict[str, Stats]:
    """Several episodes' (or datasets') statistics as one; features missing from some are kept."""
    keys = list(dict.fromkeys(k for s in stats for k in s))
    return {k: _aggregate_feature([s[k] for s in stats if k in s]) for k in keys}


class DatasetStats:
    """Episode statistics added one at a time and folded in as lerobot's writer folds them."""

    def __init__(self) -> None:
        self.total: dict[str, Stats] | None = None

    def add(self, ep: dict[str, Stats]) -> None:
        self.total = ep if self.total is None else aggregate([self.total, ep])

    def json(self) -> dict[str, dict[str, Any]]:
        """``meta/stats.json``: every array as (nested) lists."""
        return {k: {s: v.tolist() for s, v in d.items()} for k, d in (self.total or {}).items()}


def columns(ep: dict[str, Stats]) -> dict[str, Any]:
    """An episode's ``stats/<feature>/<stat>`` columns of ``meta/episodes``, as lerobot writes them."""
    return {f"stats/{k}/{s}": v.tolist() for k, d in ep.items() for s, v in d.items()}
