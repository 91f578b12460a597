"""The ``pretrain`` stage: backbone + context-free action head on the train episodes.

That pair is the **Vanilla VLA** baseline; afterwards the backbone is frozen for good (``encode``
caches its features, ``fit-policy`` never touches it). The head's weights initialise every
method's head in ``fit-policy``.

Writes ``pretrain/backbone.safetensors`` and ``pretrain/head.safetensors``; both record the train
episodes they were made from (``inputs.episodes``), which this stage verifies before reading.

A **frozen** backbone (``Backbone.frozen``: nothing of f_φ is trained, as in the paper) is run once
over every training sample, without gradients, batch by batch (``ravla.stages.frozen_cache``: kept
in ``pretrain/cache/``, which encode reuses, and across pretrain runs in the store's keyed feature
cache), and only the head is trained, on those cached features: no image is decoded in the training
loop. Image augmentation comes as a fixed number of cached views (``pretrain.views`` with
``pretrain.shift``); a shift without views is refused with such a backbone. A frozen backbone with a
trained part (``trains_features``: ``efficientnet-lite0``'s optional fusion stage) trains that part
with the head, on the cached tokens, and the cache's features are computed with it once training ends.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

from ravla.backbones.base import Backbone, feature_mask
from ravla.device import to as to_device
from ravla.distributed import Shard
from ravla.errors import RavlaError
from ravla.grounding.none import NoGrounding
from ravla.policy import checkpoint
from ravla.policy.head import DiTHead
from ravla.policy.losses import Batch, head_loss
from ravla.policy.normalize import Normalizer, read_stats
from ravla.registry import registry
from ravla.stages.context import StageContext
from ravla.stages.frozen_cache import build_cache, write_features
from ravla.store.segments import read_images, segments_of
from ravla.train.augment import random_shift
from ravla.train.loop import Step, train

log = logging.getLogger(__name__)

PRELOAD_BYTES = 1 << 30  # segment images kept in memory up to 1 GiB


def train_episodes(ctx: StageContext) -> list[int]:
    """Train-split episodes of the train tasks, refusing any held-out task (docs/architecture.md,
    "The stages of ravla compose")."""
    tasks = ctx.tasks("train")
    ctx.check_no_leak(tasks)
    eps = ctx.store.episodes
    idx = eps.select(split="train", tasks=tasks)
    ctx.check_no_leak({eps.meta(i).task for i in idx})
    if not idx:
        raise RavlaError("no train episodes in the store (run collect)", where="tasks.train")
    return idx


def run(ctx: StageContext) -> dict[str, Any]:
    spec, store = ctx.spec, ctx.store
    torch.set_num_threads(spec.pretrain.threads)
    torch.manual_seed(spec.seed)
    idx = ctx.read_episodes(train_episodes(ctx), verify=True)
    eps = store.episodes
    # training samples: every pretrain.stride-th frame (the segments' stride unless set)
    seg = segments_of(eps, idx, spec.segments.horizon, spec.pretrain.stride or spec.segments.stride)
    stats = read_stats(store.manifest())
    norm_s, norm_a = Normalizer(stats["state"]), Normalizer(stats["action"])
    states = norm_s(torch.from_numpy(seg.states))
    chunks = norm_a(torch.from_numpy(seg.chunks))
    masks = torch.from_numpy(seg.mask)
    emb = ctx.embodiment().spec()
    backbone = registry().build("backbones", spec.backbone, cameras=seg.cameras, image_size=tuple(emb.image_size))
    head = DiTHead(
        spec.head, feature_dim=backbone.feature_dim, state_dim=seg.states.shape[1], action_dim=seg.chunks.shape[2]
    )
    grounding = NoGrounding()
    dev = ctx.device
    backbone.to(dev).train(), head.to(dev).train()
    images, cache, cache_summary = None, None, None
    check_views(spec, backbone)
    if backbone.frozen:
        cache, cache_summary = build_cache(ctx, backbone, seg)
        if backbone.trains_features:  # a trained fusion stage: the cached tokens go through it in training
            backbone.train()
    else:
        cams = {c: eps.read(f"image.{c}", seg.frame[:1]) for c in seg.cameras}
        image_bytes = len(seg) * sum(a.nbytes for a in cams.values())
        # first frames of every segment: in memory when they fit comfortably, else read per batch
        images = read_images(eps, seg, np.arange(len(seg))) if image_bytes <= PRELOAD_BYTES else None

    def step(ids: np.ndarray, gen: torch.Generator, shard: Shard) -> dict[str, torch.Tensor]:
        own = shard.take(ids)  # this process's rows of the batch (all of them in one process)
        if cache is not None:  # a frozen backbone: its cached outputs (one view per sample), no image read
            rows, feats = cache.rows(own, gen), cache.features
            if feats is None:  # the cached tokens through the trained fusion stage
                h, m = backbone.features(cache.token_rows(rows, dev))
            else:
                h = torch.from_numpy(np.ascontiguousarray(feats[rows])).to(dev)
                m = feature_mask(h)
        else:
            imgs = {c: images[c][own] for c in seg.cameras} if images is not None else read_images(eps, seg, own)
            shifted = {c: random_shift(torch.from_numpy(a), spec.pretrain.shift, gen) for c, a in imgs.items()}
            _, h, m = backbone({c: a.to(dev) for c, a in shifted.items()}, [seg.instruction[i] for i in own])
        batch = to_device(Batch(h, m, states[own], chunks[own], masks[own]), dev)
        return head_loss(head, grounding, batch, None, generator=gen, shard=shard)

    summary = train(
        # a frozen backbone is no part of the step: no parameter of f_φ reaches the optimiser (with a
        # fusion stage, only its parameters do: the encoder's do not require grad)
        Step(step, head=head)
        if backbone.frozen and not backbone.trains_features
        else Step(step, backbone=backbone, head=head),
        spec.pretrain,
        len(seg),
        seed=spec.seed,
        progress=ctx.progress,
        desc="pretrain",
        device=dev,
        precision=spec.precision,
        metrics=ctx.metrics("pretrain"),
        resume=ctx.resume("pretrain", spec.pretrain.checkpoint_every),
    )
    if cache is not None and cache.features is None:  # the cache's features: the trained fusion stage's
        write_features(ctx, backbone, cache)
    backbone.cpu(), head.cpu()  # checkpoints are written from the CPU; they load onto any device
    if not ctx.main:
        return summary
    common = {
        "normalization": stats,
        "spec_hash": checkpoint.spec_hash(spec),
        "stage_hash": spec.section_hash("seed", "embodiment", "segments", "backbone", "head", "pretrain"),
        "embodiment": emb.dump(),
        "inputs": {"episodes": ctx.episodes_record(idx)},
    }
    checkpoint.save(
        checkpoint.path(ctx.dir, "backbone"),
        {
            **checkpoint.plugin_payload(
                "backbones", spec.backbone.kind, backbone, cameras=seg.cameras, image_size=list(emb.image_size)
            ),
            **common,
        },
    )
    checkpoint.save(
        checkpoint.path(ctx.dir, "head"),
        {
            "head": spec.head.model_dump(mode="json"),
            "state": head.state_dict(),
            "dims": {"feature": backbone.feature_dim, "state": seg.states.shape[1], "action": seg.chunks.shape[2]},
            **common,
        },
    )
    out = {
        **summary,
        "segments": len(seg),
        "episodes": len(idx),
        "params": {
            "backbone": sum(p.numel() for p in backbone.parameters()),
            "head": sum(p.numel() for p in head.parameters()),
        },
    }
    if cache_summary is not None:
        out["cache"] = cache_summary
    return out


def check_views(spec: Any, backbone: Backbone) -> None:
    """Refuse augmentation options that cannot mean anything with this backbone."""
    p, kind = spec.pretrain, spec.backbone.kind
    if p.views > 1 and not backbone.frozen:
        raise RavlaError(
            f"backbone '{kind}' is trained in pretrain, which shifts its images afresh every step "
            "(pretrain.shift); cached views are for a frozen backbone: set pretrain.views to 1",
            where="pretrain.views",
        )
    if p.views > 1 and not p.shift:
        raise RavlaError(
            "views after the first are the images shifted by up to pretrain.shift pixels; with shift 0 they "
            "would all be the same: set pretrain.shift (e.g. 4) or pretrain.views to 1",
            where="pretrain.views",
        )
    if backbone.frozen and p.shift and p.views == 1:
        raise RavlaError(
            f"backbone '{kind}' is frozen: its outputs are computed once and cached, so a shift applies only "
            "to cached views; set pretrain.views (e.g. 4) or pretrain.shift to 0",
            where="pretrain.shift",
        )


def summary_line(summary: dict[str, Any]) -> str:
    """``20 steps on 194 segments (6 episodes), loss 2.11 → 1.16``; a frozen backbone's cache, a resume."""
    from ravla.stages.summary import loss_change, size

    parts = [f"{summary['steps']} steps on {summary['segments']} segments ({summary['episodes']} episodes)"]
    parts += [loss_change(summary)] if loss_change(summary) else []
    cache = summary.get("cache")
    if cache:
        what = f"{cache['views']} views" if cache.get("views", 1) > 1 else "outputs"
        how = "reused" if cache.get("reused") else "cached"
        parts.append(f"frozen backbone's {what} {how} ({size(cache['samples'] * cache['bytes_per_sample'])})")
    if summary.get("resumed_from"):
        parts.append(f"resumed at step {summary['resumed_from']}")
    return ", ".join(parts)
