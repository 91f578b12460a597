"""The ``encode`` stage: H' = f_φ(V', L') for every segment of every episode, once (sec. 3.1).

For the train split (train tasks) and the context split (held-out tasks' buffer demonstrations)
it caches, under ``encode/<split>/``, per segment: the backbone's input tokens (what the retriever
reads), the features H' (padding rows zero), s', A' in raw units, the chunk mask and provenance.
``fit-retriever`` turns these into the context buffers; no later stage runs the backbone on a
buffer segment again.

With a frozen backbone, pretrain has already computed these outputs for its training samples
(``pretrain/cache/``); the train split takes them from there when the cache holds every train
segment (the same episodes, ``pretrain.stride`` left to the segments' or dividing it) instead of
running the backbone again. The context split is computed here.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ravla.device import autocast
from ravla.device import of as device_of
from ravla.policy import checkpoint
from ravla.stages.context import StageContext
from ravla.stages.pretrain import train_episodes
from ravla.store.cache import load_split, save_split
from ravla.store.segments import Segments, image_batches, segments_of

log = logging.getLogger(__name__)

SPLITS = ("train", "context")
BATCH = 64


def load_backbone(ctx_or_dir: Any) -> tuple[Any, dict[str, Any]]:
    d = ctx_or_dir.stage_dir("pretrain") if hasattr(ctx_or_dir, "stage_dir") else Path(ctx_or_dir)
    store = getattr(ctx_or_dir, "store", ctx_or_dir)  # a StageContext, a Store, or a directory
    payload = checkpoint.read_checked(checkpoint.path(d, "backbone"), required=getattr(store, "durable", True)).payload
    return checkpoint.build_plugin(
        payload, cameras=payload["cameras"], image_size=tuple(payload["image_size"])
    ), payload


@torch.no_grad()
def encode_segments(
    backbone: Any, episodes: Any, seg: Segments, progress: Any = None, desc: str = "encode", precision: str = "fp32"
) -> dict[str, np.ndarray]:
    """The backbone's tokens and features of every segment, batch by batch on the backbone's device."""
    if not len(seg):
        raise ValueError("no segments to encode")
    dev = device_of(backbone)
    tokens, tmask, feats = [], [], []
    is_text = None
    for ids, batch in image_batches(episodes, seg, BATCH, progress, desc):
        imgs = {c: torch.from_numpy(a).to(dev) for c, a in batch.items()}
        with autocast(dev, precision):
            tok, h, _ = backbone(imgs, [seg.instruction[i] for i in ids])
        tokens.append(tok.tokens.float().cpu().numpy())
        tmask.append(tok.mask.cpu().numpy())
        feats.append(h.float().cpu().numpy())
        is_text = tok.is_text.cpu().numpy()
    assert is_text is not None, "at least one batch ran"
    return {
        "tokens": np.concatenate(tokens).astype(np.float32),
        "token_mask": np.concatenate(tmask),
        "is_text": is_text,
        "features": np.concatenate(feats).astype(np.float32),
        **segment_arrays(seg),
    }


def segment_arrays(seg: Segments) -> dict[str, np.ndarray]:
    """What a cached split keeps of its segments beside the backbone's outputs."""
    return {
        "states": seg.states,
        "chunks": seg.chunks,
        "mask": seg.mask,
        "episode": seg.episode,
        "t": seg.t,
        "task": seg.task.astype(str),
        "frame": seg.frame,
    }


def context_episodes(ctx: StageContext) -> dict[str, list[int]]:
    """The buffer demonstrations per evaluated task (held-out and in-distribution): its first
    ``context.demos_per_task`` context episodes.

    A store may hold more (collected for a larger N earlier); the buffer never takes them.
    """
    eps, n = ctx.store.episodes, ctx.spec.context.demos_per_task
    return {task: eps.select(split="context", tasks=[task])[:n] for task in ctx.evaluated_tasks()}


def run(ctx: StageContext) -> dict[str, Any]:
    spec, store = ctx.spec, ctx.store
    torch.set_num_threads(spec.pretrain.threads)
    backbone, _ = load_backbone(ctx)
    backbone.to(ctx.device)
    eps = store.episodes
    train_idx = train_episodes(ctx)
    splits = {"train": train_idx, "context": [i for idx in context_episodes(ctx).values() for i in idx]}
    for idx in splits.values():  # a tampered episode is refused, never cached into a buffer that then verifies
        ctx.read_episodes(idx, verify=True)
    summary: dict[str, Any] = {}
    for split, idx in splits.items():
        d = ctx.dir / split
        if not idx:
            log.warning("encode: no %s episodes", split)
            summary[split] = {"segments": 0, "episodes": 0}
            if d.exists():
                for f in d.iterdir():
                    f.unlink()
            continue
        seg = segments_of(eps, idx, spec.segments.horizon, spec.segments.stride)
        arrays = from_pretrain_cache(ctx, seg) if split == "train" and backbone.frozen else None
        reused = arrays is not None
        if arrays is None:
            arrays = encode_segments(backbone, eps, seg, ctx.progress, desc=f"encode {split}", precision=spec.precision)
        save_split(d, arrays, seg.instruction)
        summary[split] = {
            "segments": len(seg),
            "episodes": len(idx),
            "features": list(arrays["features"].shape[1:]),
            "tokens": list(arrays["tokens"].shape[1:]),
            "bytes": sum(f.stat().st_size for f in d.iterdir() if f.is_file()),  # as stored
        }
        if reused:
            summary[split]["from"] = "pretrain/cache"
    return summary


def from_pretrain_cache(ctx: StageContext, seg: Segments) -> dict[str, np.ndarray] | None:
    """The encode arrays of ``seg`` taken from pretrain's cache of a frozen backbone's outputs, or
    None when the cache does not hold every one of its segments."""
    from ravla.stages.frozen_cache import CACHE

    d = ctx.stage_dir("pretrain") / CACHE
    if not (d / "frame.npy").is_file():
        return None
    cache = load_split(d)
    frames = np.asarray(cache["frame"])
    order = np.argsort(frames, kind="stable")
    pos = np.minimum(np.searchsorted(frames[order], seg.frame), len(frames) - 1)
    rows = order[pos]
    if not (
        len(frames)
        and np.array_equal(frames[rows], seg.frame)
        and np.array_equal(np.asarray(cache["episode"])[rows], seg.episode)
        and np.array_equal(np.asarray(cache["t"])[rows], seg.t)
    ):
        log.info("encode: pretrain's cache does not hold every train segment; encoding them")
        return None
    log.info("encode: the train split's %d segments from pretrain's cache", len(seg))
    return {
        "tokens": np.asarray(cache["tokens"][rows]),
        "token_mask": np.asarray(cache["token_mask"])[rows],
        "is_text": np.asarray(cache["is_text"]),
        "features": np.asarray(cache["features"][rows]),
        **segment_arrays(seg),
    }


def summary_line(summary: dict[str, Any]) -> str:
    """``train 194 segments (6 episodes), context 62 (2 episodes), 1.2 MB``."""
    from ravla.stages.summary import size

    splits = {k: v for k, v in summary.items() if isinstance(v, dict)}
    parts = []
    for i, (name, s) in enumerate(splits.items()):
        n = f"{s['segments']} segments" if i == 0 else str(s["segments"])
        parts.append(f"{name} {n} ({s['episodes']} episodes" + (", from pretrain's cache)" if s.get("from") else ")"))
    stored = sum(s.get("bytes") or 0 for s in splits.values())
    return ", ".join(parts) + (f", {size(stored)}" if stored else "")
