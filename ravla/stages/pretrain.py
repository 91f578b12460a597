"""The ``pretrain`` stage: backbone + context-free action head on the train episodes.

That pair is the **Vanilla VLA** baseline; afterwards the backbone is frozen for good (``encode``
caches its features, ``fit-policy`` never touches it). The head's weights initialise every
method's head in ``fit-policy``.

Writes ``pretrain/backbone.safetensors`` and ``pretrain/head.safetensors``; both record the train
episodes they were made from (``inputs.episodes``), which this stage verifies before reading.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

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
    cams = {c: eps.read(f"image.{c}", seg.frame[:1]) for c in seg.cameras}
    image_bytes = len(seg) * sum(a.nbytes for a in cams.values())
    # first frames of every segment: in memory when they fit comfortably, else read per batch
    images = read_images(eps, seg, np.arange(len(seg))) if image_bytes <= PRELOAD_BYTES else None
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

    def step(ids: np.ndarray, gen: torch.Generator, shard: Shard) -> dict[str, torch.Tensor]:
        own = shard.take(ids)  # this process's rows of the batch (all of them in one process)
        imgs = {c: images[c][own] for c in seg.cameras} if images is not None else read_images(eps, seg, own)
        shifted = {c: random_shift(torch.from_numpy(a), spec.pretrain.shift, gen) for c, a in imgs.items()}
        _, h, m = backbone({c: a.to(dev) for c, a in shifted.items()}, [seg.instruction[i] for i in own])
        batch = to_device(Batch(h, m, states[own], chunks[own], masks[own]), dev)
        return head_loss(head, grounding, batch, None, generator=gen, shard=shard)

    summary = train(
        Step(step, backbone=backbone, head=head),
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
    return {
        **summary,
        "segments": len(seg),
        "episodes": len(idx),
        "params": {
            "backbone": sum(p.numel() for p in backbone.parameters()),
            "head": sum(p.numel() for p in head.parameters()),
        },
    }
