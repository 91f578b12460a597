"""A frozen backbone's outputs of pretrain's training samples, computed once (the paper's cached
H′, sec. 3.1) — and kept across pretrain runs.

Two places hold them:

- ``pretrain/cache/``, the stage's output (listed and hashed in its manifest, checked by ``ravla
  buffer verify``): the arrays of an encode split (``ravla.store.cache``), which ``encode`` reuses
  for the train split. ``tokens``, ``token_mask`` and ``features`` have one row per sample and
  **view**: row ``v·N + i`` is view ``v`` of sample ``i``; the per-sample arrays (states, chunks,
  frames, …) have N rows, so encode's lookup by frame finds view 0, the images as rendered.
- ``<store>/.feature-cache/<key>/``: the encoder's tokens of every sample and view, keyed by what
  they are made from — the backbone's options except those that change only its features
  (``Backbone.FEATURES_ONLY``: a trained fusion stage's), the samples (their episodes' hashes and
  frames, instructions), the cameras and image size, the views, the shift and the seed, the
  precision. A pretrain that runs again (after an interruption, with other steps, head, schedule or
  fusion options) finds them there, checks their bytes against the hashes it recorded, and does not
  run the encoder again. Only the newest key is kept. Deleting the directory only costs the rebuild.

**Views** (``pretrain.views``): augmentation cannot reach outputs computed once, so it comes as a
fixed number of cached views per sample: view 0 is the images as rendered, each further view the
images shifted by up to ``pretrain.shift`` pixels (``ravla.train.augment.random_shift``), one seeded
draw per view, sample and camera. Training draws one view per sample and step.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ravla.backbones.base import Backbone, TokenBatch
from ravla.device import autocast
from ravla.device import of as device_of
from ravla.stages.context import StageContext
from ravla.store.artifacts import file_sha256
from ravla.store.cache import save_split
from ravla.store.segments import Segments, image_batches
from ravla.train.augment import random_shift

log = logging.getLogger(__name__)

CACHE = "cache"  # pretrain/cache/: the stage's output
KEYED = ".feature-cache"  # <store>/.feature-cache/<key>/: the encoder's tokens, kept across pretrain runs
KEY_FILE = "key.json"  # written last: a keyed directory without it is unfinished
TOKEN_FILES = ("tokens", "token_mask", "is_text")
BATCH = 64  # samples per encoder batch
FEATURE_BATCH = 256  # samples per batch when features are computed from cached tokens


@dataclass
class FrozenCache:
    """The cached outputs of N samples × ``views``; row ``v·n + i`` is view ``v`` of sample ``i``."""

    tokens: np.ndarray  # (views·n, T, E) float32
    token_mask: np.ndarray  # (views·n, T) bool
    is_text: np.ndarray  # (T,) bool
    features: np.ndarray | None  # (views·n, T, D) float32; None until computed (a fusion stage's: once trained)
    n: int
    views: int

    def rows(self, ids: np.ndarray, gen: torch.Generator) -> np.ndarray:
        """The rows of samples ``ids`` with one view drawn per sample (view 0 when there is one)."""
        if self.views == 1:
            return np.asarray(ids)
        v = torch.randint(0, self.views, (len(ids),), generator=gen).numpy()
        return v * self.n + np.asarray(ids)

    def token_rows(self, rows: Any, dev: torch.device) -> TokenBatch:
        """Rows ``rows`` (indices or a slice) of the cached tokens as a TokenBatch on ``dev``."""
        return TokenBatch(
            torch.from_numpy(np.require(self.tokens[rows], requirements=["C", "W"])).to(dev),
            torch.from_numpy(np.require(self.token_mask[rows], requirements=["C", "W"])).to(dev),
            torch.from_numpy(np.asarray(self.is_text)).to(dev),
        )


def cache_key(ctx: StageContext, backbone: Backbone, seg: Segments, episode_hashes: list[str]) -> str:
    """sha256 of everything the encoder's tokens of ``seg`` are made from (module docstring)."""
    spec = ctx.spec
    options = dict(spec.section_values("backbone")["backbone"])
    for name in type(backbone).FEATURES_ONLY:
        options.pop(name, None)
    h = hashlib.sha256()
    h.update(
        json.dumps(
            {
                "backbone": options,
                "cameras": list(seg.cameras),
                "image_size": list(ctx.embodiment().spec().image_size),
                "views": spec.pretrain.views,
                "shift": spec.pretrain.shift if spec.pretrain.views > 1 else 0,
                "seed": spec.seed,
                "precision": str(spec.precision),
                "episodes": episode_hashes,
                "instructions": hashlib.sha256("\n".join(seg.instruction).encode()).hexdigest(),
            },
            sort_keys=True,
        ).encode()
    )
    for a in (seg.episode, seg.t, seg.frame):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def keyed_root(ctx: StageContext) -> Path | None:
    root = ctx.store.stage_root()
    return None if root is None else Path(root) / KEYED


def build_cache(ctx: StageContext, backbone: Backbone, seg: Segments) -> tuple[FrozenCache, dict[str, Any]]:
    """The frozen backbone's tokens of every training sample and view (from the keyed cache when it
    holds them, else computed once, no grad, batched, and kept there), their features unless a
    fusion stage is trained (computed after training then: ``write_features``); the stage output
    written; returns the cache and a summary."""
    t0 = time.perf_counter()
    views = ctx.spec.pretrain.views
    hashes = [ctx.store.episodes.meta(int(i)).sha256 for i in np.unique(seg.episode)]
    key = cache_key(ctx, backbone, seg, hashes)
    root = keyed_root(ctx)
    arrays = load_keyed(root / key[:16], key) if root is not None else None
    reused = arrays is not None
    if arrays is None:
        backbone.eval()
        arrays = encode_views(ctx, backbone, seg, views)
        if root is not None and ctx.main:
            save_keyed(root, key, arrays)
    cache = FrozenCache(arrays["tokens"], arrays["token_mask"], arrays["is_text"], None, len(seg), views)
    if not backbone.trains_features:
        cache.features = features_of(backbone, cache)
    seconds = time.perf_counter() - t0
    if ctx.main:
        write_stage_cache(ctx.dir / CACHE, cache, seg, root / key[:16] if root is not None else None)
    per = (cache.tokens.nbytes + cache.token_mask.nbytes) / max(len(seg), 1)
    if cache.features is not None:
        per += cache.features.nbytes / max(len(seg), 1)
    summary = {
        "samples": len(seg),
        "views": views,
        "tokens": list(cache.tokens.shape[1:]),
        "features": [cache.tokens.shape[1], backbone.feature_dim],
        "bytes_per_sample": int(per),
        "seconds": round(seconds, 3),
        "reused": reused,
    }
    how = f"reused from {root / key[:16]}" if reused and root is not None else "computed"
    times = f" × {views} views" if views > 1 else ""
    log.info("pretrain: frozen outputs of %d samples%s %s in %.1f s", len(seg), times, how, seconds)
    return cache, summary


def encode_views(ctx: StageContext, backbone: Backbone, seg: Segments, views: int) -> dict[str, np.ndarray]:
    """The encoder's tokens of every sample, view after view (view 0 unshifted)."""
    dev = device_of(backbone)
    shift = ctx.spec.pretrain.shift
    tokens, masks, is_text = [], [], None
    for v in range(views):
        gen = torch.Generator().manual_seed(ctx.spec.seed * 1_000_003 + v)
        desc = "pretrain cache" if views == 1 else f"pretrain cache, view {v + 1}/{views}"
        for ids, batch in image_batches(ctx.store.episodes, seg, BATCH, ctx.progress, desc):
            imgs = {c: torch.from_numpy(a) for c, a in batch.items()}
            if v:
                imgs = {c: random_shift(imgs[c], shift, gen) for c in seg.cameras}
            with torch.no_grad(), autocast(dev, ctx.spec.precision):
                tb = backbone.tokens({c: a.to(dev) for c, a in imgs.items()}, [seg.instruction[i] for i in ids])
            tokens.append(tb.tokens.float().cpu().numpy())
            masks.append(tb.mask.cpu().numpy())
            is_text = tb.is_text.cpu().numpy()
    assert is_text is not None, "at least one batch ran"
    return {"tokens": np.concatenate(tokens), "token_mask": np.concatenate(masks), "is_text": is_text}


def features_of(backbone: Backbone, cache: FrozenCache) -> np.ndarray:
    """H of every cached row, from its tokens (no grad, batched)."""
    dev = device_of(backbone)
    was = backbone.training
    backbone.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(cache.tokens), FEATURE_BATCH):
            out.append(backbone.features(cache.token_rows(slice(i, i + FEATURE_BATCH), dev))[0].float().cpu().numpy())
    backbone.train(was)
    return np.concatenate(out)


def write_features(ctx: StageContext, backbone: Backbone, cache: FrozenCache) -> None:
    """With a trained fusion stage, the features of the cache once it is trained: what encode's train
    split reuses is what the trained backbone makes."""
    cache.features = features_of(backbone, cache)
    if ctx.main:
        _replace_npy(ctx.dir / CACHE / "features.npy", cache.features)


def write_stage_cache(d: Path, cache: FrozenCache, seg: Segments, keyed: Path | None) -> None:
    """``pretrain/cache/`` as an encode split; its ``tokens.npy`` a hard link to the keyed cache's (one
    copy on disk; nothing is ever written through it: every file here is written anew)."""
    from ravla.stages.encode import segment_arrays

    d.mkdir(parents=True, exist_ok=True)
    features = cache.features if cache.features is not None else np.zeros((0, 0, 0), np.float32)
    arrays = {"token_mask": cache.token_mask, "is_text": cache.is_text, "features": features, **segment_arrays(seg)}
    if keyed is not None and _link(keyed / "tokens.npy", d / "tokens.npy"):
        save_split(d, arrays, seg.instruction, present=("tokens",))
    else:
        save_split(d, {**arrays, "tokens": cache.tokens}, seg.instruction)


def _link(src: Path, dst: Path) -> bool:
    try:
        os.link(src, dst)
        return True
    except OSError:  # another filesystem, or no hard links there: the caller writes a copy
        return False


def load_keyed(d: Path, key: str) -> dict[str, np.ndarray] | None:
    """The keyed cache's arrays when ``d`` holds ``key``'s and every file's bytes match their
    recorded hashes; else None (rebuilt, with a log line saying why)."""
    record_path = d / KEY_FILE
    if not record_path.is_file():
        return None
    try:
        record = json.loads(record_path.read_text())
    except (OSError, ValueError):
        record = {}
    if record.get("key") != key:
        log.info("pretrain: %s holds another key's outputs; computing them again", d)
        return None
    for name in TOKEN_FILES:
        p = d / f"{name}.npy"
        if not p.is_file() or file_sha256(p) != (record.get("sha256") or {}).get(name):
            log.warning("pretrain: %s in %s does not match its recorded hash; computing the outputs again", p.name, d)
            return None
    return {name: np.load(d / f"{name}.npy", mmap_mode="r" if name == "tokens" else None) for name in TOKEN_FILES}


def save_keyed(root: Path, key: str, arrays: dict[str, np.ndarray]) -> None:
    """Keep ``arrays`` under ``root/<key>`` (written aside, renamed in, its key file last) and drop
    every other key's."""
    final = root / key[:16]
    tmp = root / f".{key[:16]}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    hashes = {}
    for name in TOKEN_FILES:
        np.save(tmp / f"{name}.npy", arrays[name])
        hashes[name] = file_sha256(tmp / f"{name}.npy")
    (tmp / KEY_FILE).write_text(json.dumps({"key": key, "sha256": hashes}, indent=1))
    for old in root.iterdir():
        if old != tmp:
            shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink()
    tmp.rename(final)


def _replace_npy(path: Path, a: np.ndarray) -> None:
    """Write ``a`` to ``path`` as a new file (a hard-linked old one is left as it was)."""
    tmp = path.with_name(path.name + ".tmp.npy")
    np.save(tmp, a)
    tmp.replace(path)
