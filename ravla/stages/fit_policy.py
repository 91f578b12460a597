"""The ``fit-policy`` stage: one action head per ``methods`` entry (sec. 3.3, table 1's rows).

For each method, on the train buffer of its retriever (cached H', s', A' and keys — the backbone
is not run):

* every training sample (a train segment: its own H', s_t and chunk A_t as target) gets its
  context by top-K retrieval with the spec's index over the train buffer, **excluding the
  sample's own demonstration** (over-fetching by the longest episode's segment count, then
  filtering), so the head learns to use context from *another* demonstration, as at test time;
* L_irrel's context is K segments drawn uniformly from other demonstrations each step;
* the loss is ``ravla.policy.losses.head_loss``: L_rel, plus λ·L_adhere when the method has
  ``adherence``; A^(0) is the method's ``prior``;
* a scheme that prompts the backbone with the retrieved segments (RAEA, RICL; appendix D) runs
  the frozen backbone's fusion over [query tokens; segment tokens] every step, and trains a
  prompt encoder (``ravla.policy.prompt``) with the head;
* ``fit_policy.samples: every-frame`` trains on every frame of the train episodes instead of the
  segment starts (their features and keys computed here with the frozen backbone and retriever);
  context still comes from the train buffer.

Heads start from the pretrained (context-free) head; a method that names a head of its own
(``methods[i].head``, a kind of ``ravla.heads``) starts from a fresh one of that kind, seeded by the
spec's seed and the method's position. A method with grounding ``none``, no adherence and no head
of its own *is* the Vanilla VLA: its head is the pretrained one, copied, not trained again; so is
``replay``'s, which never runs.

Each method's checkpoint records its ``fit_hash``: what its head was trained from (the method's
options but its name and sampling options, the seed / segments / index / head / fit_policy
sections, the pretrain and encode manifests and the retriever's own fit hash). A method whose
checkpoint has the hash it would get now is kept (unless the stage is forced): changing one
method's prior re-fits that method only.

Each checkpoint records in ``inputs`` the hashes of the files and the buffer it was made from
(``pretrain/head``, ``pretrain/backbone``, ``fit-retriever/<id>``, the train buffer, the cached
tokens it read); ``load_policy`` refuses it when the store holds other ones (a stale checkpoint).

Writes ``fit-policy/<method>.safetensors``; the summary has per method the loss and adherence curves
(``curve``: loss, L_rel, L_irrel, L_adhere and the hinge's active share per ``log_every`` steps).
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ravla import distributed
from ravla.backbones.base import TokenBatch, feature_mask
from ravla.data.normalize import check_stats
from ravla.device import to as to_device
from ravla.distributed import Shard
from ravla.errors import RavlaError
from ravla.grounding.base import Grounding
from ravla.policy import checkpoint
from ravla.policy.context import ContextTable
from ravla.policy.head import DiTHead
from ravla.policy.head_base import ActionHead, build_head
from ravla.policy.losses import Batch
from ravla.policy.normalize import Normalizer, read_stats
from ravla.policy.prompt import PromptEncoder
from ravla.registry import PluginSpec, registry
from ravla.spec import HeadSpec, MethodSpec
from ravla.stages.context import StageContext
from ravla.stages.encode import load_backbone
from ravla.stages.fit_retriever import method_retriever
from ravla.store.artifacts import read_manifest
from ravla.store.cache import buffer_name, load_split
from ravla.train.loop import Step, train
from ravla.train.metrics import carry_log
from ravla.version import __version__

log = logging.getLogger(__name__)

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
QUERY_BLOCK = 1024


def retrieve_excluding_own(
    index_spec: PluginSpec, keys: np.ndarray, episode: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Top-k rows (N, k) for every row's key among rows of *other* episodes; −1 where fewer exist.

    Returns (ids (N, k) int64, scores (N, k) float32).
    """
    n = len(keys)
    ids = np.full((n, k), -1, dtype=np.int64)
    scores = np.full((n, k), -np.inf, dtype=np.float32)
    if n == 0 or k == 0:
        return ids, scores
    index = registry().build("indexes", index_spec, dim=keys.shape[1])
    index.add(keys)
    own_max = int(np.bincount(episode - episode.min()).max())
    fetch = min(n, k + own_max)
    for s in range(0, n, QUERY_BLOCK):
        rows = np.arange(s, min(s + QUERY_BLOCK, n))
        sc, got = index.search(keys[rows], fetch)
        for j, r in enumerate(rows):
            ok = (got[j] >= 0) & (episode[np.maximum(got[j], 0)] != episode[r])
            sel = np.flatnonzero(ok)[:k]
            ids[r, : len(sel)] = got[j, sel]
            scores[r, : len(sel)] = sc[j, sel]
    return ids, scores


def random_other(episode: np.ndarray, own: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """(len(own), k) random rows of a buffer whose rows belong to demonstrations ``episode`` (n,),
    each from a demonstration other than ``own`` (B,), the sample's own."""
    n = len(episode)
    out = rng.integers(0, n, size=(len(own), k))
    for _ in range(8):  # redraw the few that hit their own demonstration
        bad = episode[out] == own[:, None]
        if not bad.any():
            break
        out[bad] = rng.integers(0, n, size=int(bad.sum()))
    return out


def load_head(ctx: StageContext) -> tuple[dict[str, Any], DiTHead]:
    payload = checkpoint.read_checked(
        checkpoint.path(ctx.stage_dir("pretrain"), "head"), required=ctx.store.durable
    ).payload
    dims = payload["dims"]
    head = DiTHead(
        HeadSpec.model_validate(payload["head"]),
        feature_dim=dims["feature"],
        state_dim=dims["state"],
        action_dim=dims["action"],
    )
    head.load_state_dict(payload["state"])
    return payload, head


@dataclass
class Samples:
    """Training samples: features, keys, states, target chunks (normalised), and their input tokens."""

    features: torch.Tensor  # (N, T, D) H_t
    keys: torch.Tensor  # (N, key_dim) the retriever's key of each sample (query of its retrieval)
    states: torch.Tensor  # (N, S)
    chunks: torch.Tensor  # (N, h, A)
    mask: torch.Tensor  # (N, h) bool
    episode: np.ndarray  # (N,) int64 the sample's demonstration (excluded from its context)
    tokens: torch.Tensor | None = None  # (N, n_tok, E) backbone input tokens
    token_mask: torch.Tensor | None = None  # (N, n_tok) bool

    def __len__(self) -> int:
        return int(self.features.shape[0])


def segment_samples(table: ContextTable) -> Samples:
    """The train buffer's own segments (segment starts, every ``stride``-th frame) as samples."""
    return Samples(
        table.features,
        table.keys,
        table.states,
        table.chunks,
        table.mask,
        table.episode,
        table.tokens,
        table.token_mask,
    )


def frame_samples(ctx: StageContext, rid: str, norm_s: Normalizer, norm_a: Normalizer) -> Samples:
    """Every frame of the train episodes, encoded by the frozen backbone and keyed by the retriever."""
    from ravla.stages.encode import encode_segments
    from ravla.stages.fit_retriever import tokens_of
    from ravla.stages.pretrain import train_episodes
    from ravla.store.segments import segments_of

    spec, eps = ctx.spec, ctx.store.episodes
    backbone, _ = load_backbone(ctx)
    seg = segments_of(eps, ctx.read_episodes(train_episodes(ctx)), spec.segments.horizon, 1)
    arrays = encode_segments(backbone, eps, seg, ctx.progress, desc="fit-policy encode frames")
    r_payload = checkpoint.read_checked(
        checkpoint.path(ctx.stage_dir("fit-retriever"), rid), required=ctx.store.durable
    ).payload
    retriever = checkpoint.build_plugin(r_payload, token_dim=r_payload["token_dim"], cameras=r_payload["cameras"])
    keys = []
    with torch.no_grad():
        for s in range(0, len(seg), QUERY_BLOCK):
            ids = np.arange(s, min(s + QUERY_BLOCK, len(seg)))
            imgs = None
            if retriever.needs_images:
                imgs = {c: torch.from_numpy(eps.read(f"image.{c}", seg.frame[ids])) for c in seg.cameras}
            keys.append(retriever.embed(tokens_of(arrays, ids), imgs))
    return Samples(
        torch.from_numpy(arrays["features"]),
        torch.cat(keys),
        norm_s(torch.from_numpy(seg.states)),
        norm_a(torch.from_numpy(seg.chunks)),
        torch.from_numpy(seg.mask),
        seg.episode,
        torch.from_numpy(arrays["tokens"]),
        torch.from_numpy(arrays["token_mask"]),
    )


def retrieve_for(index_spec: PluginSpec, table: ContextTable, samples: Samples, k: int) -> np.ndarray:
    """Top-k train-buffer rows (N, k) for every sample, from demonstrations other than its own."""
    if samples.keys is table.keys:  # the samples are the buffer's own segments
        return retrieve_excluding_own(index_spec, table.keys.numpy(), table.episode, k)[0]
    index = registry().build("indexes", index_spec, dim=int(table.keys.shape[1]))
    index.add(table.keys.numpy())
    # over-fetch by the longest demonstration's segment count, then drop the sample's own
    fetch = min(len(table), k + int(np.bincount(table.episode - table.episode.min()).max()))
    ids = np.full((len(samples), k), -1, dtype=np.int64)
    for s in range(0, len(samples), QUERY_BLOCK):
        rows = np.arange(s, min(s + QUERY_BLOCK, len(samples)))
        _, got = index.search(samples.keys[rows].numpy(), fetch)
        for j, r in enumerate(rows):
            ok = (got[j] >= 0) & (table.episode[np.maximum(got[j], 0)] != samples.episode[r])
            sel = np.flatnonzero(ok)[:k]
            ids[r, : len(sel)] = got[j, sel]
    return ids


def method_inputs(ctx: StageContext, rid: str, train_buffer: str, grounding: Grounding) -> dict[str, Any]:
    """The hashes of what the method's checkpoint is made from (files, buffer, tokens)."""
    pre, fr = ctx.stage_dir("pretrain"), ctx.stage_dir("fit-retriever")
    files = [checkpoint.path(pre, "head"), checkpoint.path(pre, "backbone"), checkpoint.path(fr, rid)]
    out: dict[str, Any] = {}
    for f in files:
        out[checkpoint.input_key(f)] = checkpoint.file_sha256(f) if f.is_file() else "missing"
    out[f"buffer:{train_buffer}"] = ctx.store.buffer_digest(train_buffer)
    if grounding.conditions_backbone:
        for name in ("tokens.npy", "token_mask.npy", "is_text.npy"):
            f = ctx.stage_dir("encode") / "train" / name
            out[f"encode/train/{name}"] = checkpoint.file_sha256(f) if f.is_file() else "missing"
    if ctx.spec.fit_policy.samples != "segment-starts":  # every frame: read from the episodes themselves
        from ravla.stages.pretrain import train_episodes

        out["episodes"] = ctx.episodes_record(train_episodes(ctx))
    return out


def method_fit_hash(
    ctx: StageContext, method: MethodSpec, rid: str, buf: Any, inputs: dict[str, Any] | None = None
) -> str:
    """What the method's head is trained from (module docstring, plus the train buffer's contents
    and ``inputs``, the hashes of the files it is made from)."""
    spec = ctx.spec
    r_ckpt = checkpoint.path(ctx.stage_dir("fit-retriever"), rid)
    try:
        r_hash = checkpoint.load(r_ckpt).get("fit_hash") or checkpoint.file_sha256(r_ckpt)
    except RavlaError:
        r_hash = "missing"
    h = hashlib.sha256()
    for a in (buf.keys, buf.chunks, buf.episode, buf.task.astype(str)):
        h.update(np.ascontiguousarray(a).tobytes())
    payload = {
        "method": method.fit_dump(),
        "retriever": r_hash,
        "version": __version__,
        "buffer": h.hexdigest(),
        "sections": spec.section_hash("seed", "segments", "index", "head", "fit_policy"),
        "inputs": {s: (read_manifest(ctx.store, s) or {}).get("hash", "missing") for s in ("pretrain", "encode")},
        "files": inputs or {},
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def kept_checkpoint(ctx: StageContext, method: MethodSpec, digest: str) -> tuple[dict[str, Any], Path] | None:
    """A checkpoint of any method trained from the same inputs (``fit_hash``), unless forced: from
    the stage's last finished run, or from this run (another method of the same options); with its path."""
    if ctx.force:
        return None
    own = checkpoint.path(ctx.previous, method.name)
    dirs = [ctx.previous] + ([ctx.dir] if ctx.dir != ctx.previous else [])
    for path in [own] + sorted(p for d in dirs for p in d.glob(f"*{checkpoint.EXT}") if p != own):
        try:
            # this run's own directory has no manifest yet: what it wrote there is its own
            payload = checkpoint.read_checked(path, required=ctx.store.durable and path.parent != ctx.dir).payload
        except RavlaError:
            continue
        if payload.get("fit_hash") == digest:
            return payload, path
    return None


def fit_method(ctx: StageContext, method: MethodSpec, index: int) -> dict[str, Any]:
    spec, store = ctx.spec, ctx.store
    if not NAME.match(method.name):
        raise RavlaError(f"method name '{method.name}' must match {NAME.pattern}", where=f"methods[{index}].name")
    rid, _ = method_retriever(spec, method)
    buf = store.read_buffer(buffer_name("train", rid))
    ctx.check_no_leak(set(np.unique(buf.task.astype(str)).tolist()))
    grounding: Grounding = registry().build("grounding", method.grounding)
    inputs = method_inputs(ctx, rid, buffer_name("train", rid), grounding)
    digest = method_fit_hash(ctx, method, rid, buf, inputs)
    found = kept_checkpoint(ctx, method, digest) if ctx.main else None
    if distributed.broadcast(found is not None):  # every process keeps (or trains) the same methods
        if not ctx.main:
            return {}
        assert found is not None, "the main process found the checkpoint it broadcast"
        kept, kept_path = found
        carry_log(kept_path.parent, kept["method"]["name"], ctx.dir, method.name)
        checkpoint.save(
            checkpoint.path(ctx.dir, method.name),
            {
                **kept,
                "method": spec.resolved()["methods"][index],
                "spec_hash": checkpoint.spec_hash(spec),
                "spec": spec.resolved(),
            },
        )
        return {**kept.get("summary", {}), "kept": kept["method"]["name"]}
    stats = read_stats(store.manifest())
    norm_s, norm_a = Normalizer(stats["state"]), Normalizer(stats["action"])
    if buf.attrs.get("normalization") is not None:
        check_stats(stats, buf.attrs["normalization"], where=f"buffer {buffer_name('train', rid)}")
    table = ContextTable(buf, norm_s, norm_a)
    head: ActionHead
    head_ckpt, head = load_head(ctx)
    head_kind, head_options = "dit", head_ckpt["head"]
    if method.head is not None:  # a head of the method's own: fresh, seeded, not the pretrained one
        head_kind, head_options = method.head.kind, method.head.options.model_dump(mode="json")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(spec.seed + index)
            dims = head_ckpt["dims"]
            head = build_head(
                method.head.kind,
                method.head.options,
                feature_dim=dims["feature"],
                state_dim=dims["state"],
                action_dim=dims["action"],
                where=f"methods[{index}].head",
            )
    out: dict[str, Any] = {
        "grounding": method.grounding.kind,
        "k": grounding.k,
        "retriever": rid,
        "adherence": method.adherence is not None,
        "prior": method.resolved_prior.model_dump(),
    }
    if method.adherence is not None:
        out["hinge"] = method.adherence.hinge  # where the hinge is taken: per batch or per sample
    if method.head is not None:
        out["head"] = head_kind
    prompt = None
    if (not grounding.uses_context and method.adherence is None and method.head is None) or not grounding.needs_head:
        out["reused"] = "pretrain"  # the Vanilla VLA is the pretrained pair itself; replay runs no head
        summary: dict[str, Any] = {"steps": 0}
    else:
        summary, prompt = train_method(ctx, method, index, grounding, head, table, rid, norm_s, norm_a, out, digest)
    out.update(summary)
    if not ctx.main:
        return out
    resolved = spec.resolved()["methods"][index]
    checkpoint.save(
        checkpoint.path(ctx.dir, method.name),
        {
            "method": resolved,
            "inputs": inputs,
            "spec": spec.resolved(),
            "grounding": method.grounding.dump(),
            "head": head_options,
            "head_kind": head_kind,
            "dims": head_ckpt["dims"],
            "state": head.state_dict(),
            "retriever_id": rid,
            "index": spec.index.dump(),
            "normalization": stats,
            "embodiment": head_ckpt["embodiment"],
            "spec_hash": checkpoint.spec_hash(spec),
            "stage_hash": spec.section_hash("seed", "segments", "index", "methods", "head", "fit_policy"),
            "train_buffer": buffer_name("train", rid),
            "fit_hash": digest,
            "grounding_state": grounding.state(),
            "prompt": None if prompt is None else {"token_dim": prompt.token_dim, "state": prompt.state_dict()},
            "summary": {k: v for k, v in out.items() if k != "resumed_from"},  # the bytes of an uninterrupted run
        },
    )
    return out


def train_method(
    ctx: StageContext,
    method: MethodSpec,
    index: int,
    grounding: Grounding,
    head: ActionHead,
    table: ContextTable,
    rid: str,
    norm_s: Normalizer,
    norm_a: Normalizer,
    out: dict[str, Any],
    fit_hash: str = "",
) -> tuple[dict[str, Any], PromptEncoder | None]:
    """Train one method's head (and prompt encoder); returns its summary and the encoder. ``fit_hash``
    (what the head is trained from) names its resume checkpoint."""
    spec, dev = ctx.spec, ctx.device
    backbone = prompt = is_text = None
    if grounding.conditions_backbone:
        split = load_split(ctx.stage_dir("encode") / "train")
        table.attach_tokens(split["tokens"], split["token_mask"])
        is_text = torch.from_numpy(np.asarray(split["is_text"]))
        backbone, _ = load_backbone(ctx)
        backbone.eval().requires_grad_(False)  # frozen after pretrain, as for every method
        prompt = PromptEncoder(backbone.token_dim, head.state_dim, head.action_dim, head.horizon).to(dev)
        backbone.to(dev)
        is_text = is_text.to(dev)
    samples = (
        segment_samples(table)
        if spec.fit_policy.samples == "segment-starts"
        else frame_samples(ctx, rid, norm_s, norm_a)
    )
    k = max(grounding.k, 1)
    ids = retrieve_for(spec.index, table, samples, k)
    out["samples"], out["context_found"] = len(samples), float((ids >= 0).all(axis=1).mean())
    nearest = table.gather(ids[:, :1], samples.keys).distance  # (N,) RICL's d of every training sample
    grounding.fit(nearest)
    out.update({f"grounding_{k_}": v for k_, v in grounding.state().items()})
    w = grounding.interpolation(nearest)
    if w is not None:  # RICL's weight over the training samples, with the scale just fitted
        from ravla.evaluate.metrics import weight_stats

        cap = getattr(grounding.options, "max_weight", None)
        out["interpolation"] = weight_stats(w[torch.isfinite(nearest)].tolist(), cap)
    rng = np.random.default_rng(spec.seed + 1 + index)

    def features(rows: np.ndarray, c: Any) -> tuple[torch.Tensor, torch.Tensor]:
        if prompt is None:
            f = samples.features[rows].to(dev)
            return f, feature_mask(f)
        # prompting the backbone: loaded above with the encoder, and the samples carry their input tokens
        assert backbone is not None and is_text is not None, "loaded with the prompt encoder"
        assert samples.tokens is not None and samples.token_mask is not None, "the samples' tokens are attached"
        query = TokenBatch(samples.tokens[rows].to(dev), samples.token_mask[rows].to(dev), is_text)
        return backbone.features(grounding.backbone_input(query, c, prompt))

    def step(batch_ids: np.ndarray, gen: torch.Generator, shard: Shard) -> dict[str, torch.Tensor]:
        rows = shard.take(batch_ids)  # this process's samples (all of them in one process)
        c = to_device(table.gather(ids[rows], samples.keys[rows]), dev)
        rc = None
        if method.adherence:  # drawn for the whole batch, as in one process, then this process's rows
            other = shard.take(random_other(table.episode, samples.episode[batch_ids], k, rng))
            rc = to_device(table.gather(other, samples.keys[rows]), dev)
        f, m = features(rows, c)
        fi, mi = features(rows, rc) if (rc is not None and prompt is not None) else (None, None)
        batch = to_device(Batch(f, m, samples.states[rows], samples.chunks[rows], samples.mask[rows], fi, mi), dev)
        return head.loss(grounding, batch, c, rc, method.adherence, generator=gen, prior=method.prior, shard=shard)

    head.to(dev).train()
    summary = train(
        Step(step, rngs={"adherence": rng}, head=head, prompt=prompt),
        spec.fit_policy,
        len(samples),
        seed=spec.seed + index,
        progress=ctx.progress,
        desc=f"fit-policy {method.name}",
        device=dev,
        precision=spec.precision,
        metrics=ctx.metrics(method.name),
        resume=ctx.resume(method.name, spec.fit_policy.checkpoint_every, fit_hash),
    )
    head.cpu().eval()  # checkpoints are written from the CPU; they load onto any device
    if prompt is not None:
        prompt.cpu()
    return summary, prompt


def run(ctx: StageContext) -> dict[str, Any]:
    spec = ctx.spec
    torch.set_num_threads(spec.fit_policy.threads)
    torch.manual_seed(spec.seed)
    ctx.check_no_leak(ctx.tasks("train"))
    if not spec.methods:
        raise RavlaError("no methods to train; add entries to 'methods'", where="methods")
    return {m.name: fit_method(ctx, m, i) for i, m in enumerate(spec.methods)}


def summary_line(summary: dict[str, Any]) -> str:
    """Per method its loss first → last: ``20 steps: ricl-r loss 33 → 53, ra-vla loss 1.70 → 0.948;
    vanilla, replay: pretrain's head``."""
    from ravla.stages.summary import loss_change

    trained, reused, kept = [], [], []
    steps = set()
    for name, m in summary.items():
        if not isinstance(m, dict):
            continue
        if m.get("kept"):
            kept.append(name)
        elif m.get("steps"):
            steps.add(m["steps"])
            trained.append(f"{name} {loss_change(m)}".strip())
        else:
            reused.append((name, m.get("reused")))
    parts = []
    if trained:
        parts.append((f"{steps.pop()} steps: " if len(steps) == 1 else "") + ", ".join(trained))
    for source in dict.fromkeys(r for _, r in reused):
        names = ", ".join(n for n, r in reused if r == source)
        parts.append(f"{names}: {source}'s head" if source else f"{names}: no training")
    if kept:
        parts.append(f"{', '.join(kept)}: kept (up to date)")
    return "; ".join(parts)
