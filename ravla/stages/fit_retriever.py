"""The ``fit-retriever`` stage: behavioural alignment of the retriever (sec. 3.2), then the buffers.

1. Behavioural pairs: for each train task, pairs of its demonstrations are aligned by DTW on their
   action sequences (``ravla.data.dtw.aligned_pairs``); aligned segments are positives.
2. A trainable retriever (``action-aware``) is trained with its own ``alignment_loss`` (InfoNCE, τ
   from its options) on batches of positive pairs, every other segment of the batch a negative.
   Others (``visual``, ``siglip2``) are used as they are.
3. Keys z' for every segment of the train and context splits; the context buffers are written with
   ``store.write_buffer``: ``train`` and ``context`` for the spec's retriever, ``train@<id>`` and
   ``context@<id>`` for a method's own retriever (``methods[i].retriever``).

A retriever whose checkpoint was made from the same inputs (its options, the seed, segments,
fit_retriever, the encode stage's manifest and ravla's version: its ``fit_hash``) and whose
buffers exist is kept as it is, so that a change to one method's other options (its prior, say)
neither re-trains the retrievers nor, through them, re-fits the other methods.

Its summary reports the retrieval alignment accuracy (docs/evaluation.md) on the held-out tasks'
context demonstrations, for every retriever (and for a trainable one, before training too).
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from typing import Any

import numpy as np
import torch

from ravla import distributed
from ravla.backbones.base import TokenBatch
from ravla.data.dtw import aligned_pairs
from ravla.device import to as to_device
from ravla.distributed import Shard
from ravla.errors import RavlaError
from ravla.policy import checkpoint
from ravla.registry import PluginSpec, registry
from ravla.retrievers.alignment import alignment_accuracy
from ravla.spec import MethodSpec, Spec
from ravla.stages.context import StageContext
from ravla.store.artifacts import read_manifest
from ravla.store.base import BufferData
from ravla.store.cache import DEFAULT, buffer_name, load_split
from ravla.store.segments import episode_actions
from ravla.train.loop import Step, train
from ravla.train.metrics import carry_log

log = logging.getLogger(__name__)

MAX_PAIRS_PER_TASK = 256  # demonstration pairs aligned per task (all of them when fewer)
BATCH = 256  # segments embedded at once when writing keys


def retriever_id(spec: Spec, rs: PluginSpec | None) -> str:
    """``default`` for the spec's retriever, else ``<kind>-<hash of its options>``."""
    if rs is None or rs.dump() == spec.retriever.dump():
        return DEFAULT
    return f"{rs.kind}-{hashlib.sha256(json.dumps(rs.dump(), sort_keys=True).encode()).hexdigest()[:8]}"


def method_retriever(spec: Spec, method: MethodSpec) -> tuple[str, PluginSpec]:
    rid = retriever_id(spec, method.retriever)
    if rid == DEFAULT or method.retriever is None:  # retriever_id is DEFAULT when it is None
        return rid, spec.retriever
    return rid, method.retriever


def retrievers(spec: Spec) -> dict[str, PluginSpec]:
    out = {DEFAULT: spec.retriever}
    for m in spec.methods:
        rid, rs = method_retriever(spec, m)
        out.setdefault(rid, rs)
    return out


def fit_hash(spec: Spec, rs: PluginSpec, encode_hash: str, inputs: dict[str, Any] | None = None) -> str:
    """What a retriever's weights and keys are made from (``inputs``: the files' and episodes' hashes)."""
    from ravla.version import __version__

    payload = {
        "retriever": rs.dump(),
        "sections": spec.section_hash("seed", "segments", "fit_retriever"),
        "encode": encode_hash,
        "version": __version__,
        "inputs": inputs or {},
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def _reusable(ctx: StageContext, rid: str, digest: str, splits: list[str]) -> dict[str, Any] | None:
    """The summary of retriever ``rid`` when its checkpoint and buffers are from the same inputs (the
    buffers those the checkpoint records); the checkpoint is then carried into this run's outputs."""
    path = checkpoint.path(ctx.previous, rid)
    if getattr(ctx, "force", False) or not path.is_file():
        return None
    try:
        old = checkpoint.read_checked(path, required=ctx.store.durable).payload
        have = set(ctx.store.buffers())
        if old.get("fit_hash") != digest or not all(buffer_name(s, rid) in have for s in splits):
            return None
        made = old.get("outputs") or {}
        if any(
            made.get(f"buffer:{buffer_name(s, rid)}") != ctx.store.buffer_digest(buffer_name(s, rid)) for s in splits
        ):
            return None
    except RavlaError:
        return None
    if path.parent != ctx.dir:
        shutil.copy2(path, checkpoint.path(ctx.dir, rid))
        carry_log(path.parent, rid, ctx.dir)
    return {**(old.get("info") or {}), "reused": True}


def tokens_of(split: dict[str, np.ndarray], ids: np.ndarray) -> TokenBatch:
    return TokenBatch(
        torch.from_numpy(np.asarray(split["tokens"][ids])),
        torch.from_numpy(split["token_mask"][ids]),
        torch.from_numpy(split["is_text"]),
    )


def images_of(
    episodes: Any, split: dict[str, np.ndarray], ids: np.ndarray, cameras: list[str]
) -> dict[str, torch.Tensor]:
    frames = split["frame"][ids]
    return {c: torch.from_numpy(episodes.read(f"image.{c}", frames)) for c in cameras}


def embed_all(retriever: Any, episodes: Any, split: dict[str, np.ndarray], cameras: list[str]) -> np.ndarray:
    out = []
    with torch.no_grad():
        for s in range(0, len(split["episode"]), BATCH):
            ids = np.arange(s, min(s + BATCH, len(split["episode"])))
            imgs = images_of(episodes, split, ids, cameras) if retriever.needs_images else None
            out.append(retriever.embed(tokens_of(split, ids), imgs).numpy())
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, retriever.dim), np.float32)


def episode_segments(split: dict[str, np.ndarray]) -> dict[int, np.ndarray]:
    """Episode → its segment rows, in time order."""
    out: dict[int, list[int]] = {}
    for row, e in enumerate(split["episode"]):
        out.setdefault(int(e), []).append(row)
    return {e: np.asarray(sorted(rows, key=lambda r: split["t"][r]), dtype=np.int64) for e, rows in out.items()}


def dtw_pairs(
    episodes: Any, split: dict[str, np.ndarray], rng: np.random.Generator, max_pairs_per_task: int = MAX_PAIRS_PER_TASK
) -> np.ndarray:
    """Positive pairs (P, 2) of segment rows, from DTW over pairs of demonstrations of one task."""
    by_ep = episode_segments(split)
    by_task: dict[str, list[int]] = {}
    for e, rows in by_ep.items():
        by_task.setdefault(str(split["task"][rows[0]]), []).append(e)
    actions = {e: episode_actions(episodes, e) for e in by_ep}
    pairs = []
    for _task, eps in sorted(by_task.items()):
        combos = [(a, b) for a in eps for b in eps if a != b]
        if len(combos) > max_pairs_per_task:
            combos = [combos[i] for i in rng.choice(len(combos), max_pairs_per_task, replace=False)]
        for a, b in combos:
            ra, rb = by_ep[a], by_ep[b]
            p = aligned_pairs(actions[a], actions[b], split["t"][ra], split["t"][rb])
            pairs.append(np.stack([ra[p[:, 0]], rb[p[:, 1]]], axis=1))
    return np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)


def held_out_alignment(
    retriever: Any,
    episodes: Any,
    split: dict[str, np.ndarray] | None,
    cameras: list[str],
    keys: np.ndarray | None = None,
) -> dict[str, float]:
    """Per held-out task: alignment accuracy between its first two context demonstrations."""
    if split is None:
        return {}
    keys = embed_all(retriever, episodes, split, cameras) if keys is None else keys
    by_ep = episode_segments(split)
    by_task: dict[str, list[int]] = {}
    for e, rows in by_ep.items():
        by_task.setdefault(str(split["task"][rows[0]]), []).append(e)
    out = {}
    for task, eps in sorted(by_task.items()):
        if len(eps) < 2:
            continue
        ra, rb = by_ep[eps[0]], by_ep[eps[1]]
        pairs = aligned_pairs(
            episode_actions(episodes, eps[0]), episode_actions(episodes, eps[1]), split["t"][ra], split["t"][rb]
        )
        out[task] = round(alignment_accuracy(keys[ra], keys[rb], pairs), 4)
    return out


def fit(
    retriever: Any,
    episodes: Any,
    split: dict[str, np.ndarray],
    pairs: np.ndarray,
    spec: Any,
    *,
    seed: int,
    progress: Any = None,
    device: torch.device | None = None,
    precision: str = "fp32",
    metrics: Any = None,
    resume: Any = None,
) -> dict[str, Any]:
    """Train a retriever with its ``alignment_loss`` (InfoNCE) on positive pairs (P, 2) of rows of
    ``split`` (``metrics``, ``resume``: as :func:`ravla.train.loop.train` takes them).

    Under torchrun each process embeds its share of the batch's pairs and InfoNCE sees every
    process's embeddings (``Shard.gather``), so the negatives are the whole batch's, as in one process."""
    cameras = getattr(retriever, "cameras", [])
    dev = device or torch.device("cpu")
    retriever.to(dev).train()

    def step(ids: np.ndarray, gen: torch.Generator, shard: Shard) -> dict[str, torch.Tensor]:
        # a segment twice in one batch would be its own negative: keep each segment once
        seen: set[int] = set()
        keep = []
        for i in ids:
            a, b = (int(x) for x in pairs[i])
            if a not in seen and b not in seen and a != b:
                seen.update((a, b))
                keep.append((a, b))
        mine = shard.sub(len(keep))  # the kept pairs, split over the processes
        p = mine.take(np.asarray(keep, dtype=np.int64))
        rows = np.concatenate([p[:, 0], p[:, 1]])
        imgs = images_of(episodes, split, rows, cameras) if retriever.needs_images else None
        z = retriever.embed(to_device(tokens_of(split, rows), dev), to_device(imgs, dev))
        return {"loss": retriever.alignment_loss(mine.gather(z[: len(p)]), mine.gather(z[len(p) :]))}

    summary = train(
        Step(step, retriever=retriever),
        spec,
        len(pairs),
        seed=seed,
        progress=progress,
        desc="fit-retriever",
        device=dev,
        precision=precision,
        metrics=metrics,
        resume=resume,
    )
    retriever.cpu().eval()  # keys are embedded, and the checkpoint written, from the CPU
    return summary


def buffer_data(split: dict[str, np.ndarray], keys: np.ndarray, attrs: dict[str, Any]) -> BufferData:
    return BufferData(
        keys=keys,
        features=np.asarray(split["features"]),
        states=split["states"],
        chunks=split["chunks"],
        mask=split["mask"],
        episode=split["episode"],
        t=split["t"],
        task=split["task"].astype(object),
        attrs=attrs,
    )


def run(ctx: StageContext) -> dict[str, Any]:
    spec, store = ctx.spec, ctx.store
    torch.set_num_threads(spec.fit_retriever.threads)
    torch.manual_seed(spec.seed)
    enc = ctx.stage_dir("encode")
    train_split = load_split(enc / "train")
    ctx.check_no_leak(set(np.unique(train_split["task"]).tolist()))
    context_split = load_split(enc / "context") if (enc / "context" / "episode.npy").is_file() else None
    if context_split is not None and len(context_split["episode"]) == 0:
        context_split = None
    bb_path = checkpoint.path(ctx.stage_dir("pretrain"), "backbone")
    backbone_ckpt, bb_sha = checkpoint.read_checked(bb_path, required=ctx.store.durable)
    cameras = list(backbone_ckpt["cameras"])
    # what every retriever here is made from: the backbone, the cached tokens, the episodes (DTW)
    ctx.read_episodes(np.unique(train_split["episode"]).tolist())
    if context_split is not None:
        ctx.read_episodes(np.unique(context_split["episode"]).tolist())
    inputs: dict[str, Any] = {checkpoint.input_key(bb_path): bb_sha, "episodes": ctx.episodes_record()}
    for split_dir in (enc / "train", enc / "context"):
        for f in sorted(split_dir.glob("*")) if split_dir.is_dir() else []:
            inputs[f"encode/{split_dir.name}/{f.name}"] = checkpoint.file_sha256(f)
    token_dim = int(train_split["tokens"].shape[-1])
    rng = np.random.default_rng(spec.seed)
    eps = store.episodes
    pairs = None
    summary: dict[str, Any] = {}
    encode_hash = (read_manifest(store, "encode") or {}).get("hash", "missing")
    splits = ["train"] + (["context"] if context_split is not None else [])
    for rid, rs in retrievers(spec).items():
        digest = fit_hash(spec, rs, encode_hash, inputs)
        kept = _reusable(ctx, rid, digest, splits) if ctx.main else None
        if distributed.broadcast(kept is not None):  # every process skips (or trains) the same retrievers
            summary[rid] = kept
            continue
        retriever = registry().build("retrievers", rs, token_dim=token_dim, cameras=cameras)
        info: dict[str, Any] = {"kind": rs.kind}
        outputs: dict[str, str] = {}  # the buffers it keyed, by digest: a reader checks it gets these
        if retriever.trainable:
            if pairs is None:
                pairs = dtw_pairs(eps, train_split, rng)
                log.info("fit-retriever: %d DTW-aligned pairs", len(pairs))
            info["pairs"] = int(len(pairs))
            info["alignment_untrained"] = held_out_alignment(retriever, eps, context_split, cameras)
            if len(pairs):
                info.update(
                    fit(
                        retriever,
                        eps,
                        train_split,
                        pairs,
                        spec.fit_retriever,
                        seed=spec.seed,
                        progress=ctx.progress,
                        device=ctx.device,
                        precision=spec.precision,
                        metrics=ctx.metrics(rid),
                        resume=ctx.resume(rid, spec.fit_retriever.checkpoint_every, digest),
                    )
                )
        if not ctx.main:  # rank 0 alone embeds the buffers and writes them
            continue
        attrs = {
            "retriever": rs.dump(),
            "retriever_id": rid,
            "spec_hash": checkpoint.spec_hash(spec),
            "normalization": store.manifest().get("normalization"),
            "segments": spec.segments.model_dump(),
        }
        for split_name, split in (("train", train_split), ("context", context_split)):
            if split is None:
                continue
            keys = embed_all(retriever, eps, split, cameras)
            store.write_buffer(buffer_name(split_name, rid), buffer_data(split, keys, {**attrs, "split": split_name}))
            if split_name == "context":
                info["alignment"] = held_out_alignment(retriever, eps, split, cameras, keys)
            info[f"{split_name}_segments"] = int(len(keys))
            outputs[f"buffer:{buffer_name(split_name, rid)}"] = store.buffer_digest(buffer_name(split_name, rid))
        checkpoint.save(
            checkpoint.path(ctx.dir, rid),
            {
                **checkpoint.plugin_payload("retrievers", rs.kind, retriever),
                "token_dim": token_dim,
                "cameras": cameras,
                "normalization": store.manifest().get("normalization"),
                "spec_hash": checkpoint.spec_hash(spec),
                "fit_hash": digest,
                "info": info,
                "inputs": inputs,
                "outputs": outputs,
            },
        )
        summary[rid] = info
    return summary


def summary_line(summary: dict[str, Any]) -> str:
    """Per retriever: ``default: 20 steps, loss 3.54 → 2.66, held-out alignment 0.111 → 0.444`` (kept:
    the same numbers, from the run that trained it)."""
    from ravla.stages.summary import loss_change, num

    parts = []
    for rid, info in summary.items():
        if not isinstance(info, dict):
            continue
        bits = [f"{info['steps']} steps" if info.get("steps") else "not trained"]
        bits += [loss_change(info)] if loss_change(info) else []
        after, before = info.get("alignment") or {}, info.get("alignment_untrained") or {}
        if after:
            mean = sum(after.values()) / len(after)
            start = f"{num(sum(before.values()) / len(before))} → " if before else ""
            bits.append(f"held-out alignment {start}{num(mean)}")
        parts.append(f"{rid}{' (kept)' if info.get('reused') else ''}: " + ", ".join(bits))
    return "; ".join(parts) or "no retriever to fit"
