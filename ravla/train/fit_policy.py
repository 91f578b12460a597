"""The ``fit-policy`` stage: one action head per ``methods`` entry (sec. 3.3, table 1's rows).

For each method, on the train buffer of its retriever (cached H', s', A' and keys — the backbone
is not run):

* every training sample (a train segment: its own H', s_t and chunk A_t as target) gets its
  context by top-K retrieval with the spec's index over the train buffer, **excluding the
  sample's own demonstration** (over-fetching by the longest episode's segment count, then
  filtering), so the head learns to use context from *another* demonstration, as at test time;
* L_irrel's context is K segments drawn uniformly from other demonstrations each step;
* the loss is ``ravla.policy.losses.head_loss``: L_rel, plus λ·L_adhere when the method has
  ``adherence``.

Heads start from the pretrained (context-free) head. A method with grounding ``none`` and no
adherence *is* the Vanilla VLA: its head is the pretrained one, copied, not trained again.

Writes ``fit-policy/<method>.pt``.
"""

from __future__ import annotations

import logging
import re
from typing import Any

import numpy as np
import torch

from ravla.backbones.base import feature_mask
from ravla.compose import StageContext
from ravla.data.normalize import check_stats
from ravla.errors import RavlaError
from ravla.grounding.base import Grounding
from ravla.policy import checkpoint
from ravla.policy.context import ContextTable
from ravla.policy.head import ActionHead
from ravla.policy.losses import Batch, head_loss
from ravla.policy.normalize import Normalizer, read_stats
from ravla.registry import PluginSpec, registry
from ravla.spec import HeadSpec, MethodSpec
from ravla.train.fit_retriever import buffer_name, method_retriever
from ravla.train.loop import train

log = logging.getLogger(__name__)

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
QUERY_BLOCK = 1024


def retrieve_excluding_own(index_spec: PluginSpec, keys: np.ndarray, episode: np.ndarray, k: int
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


def random_other(episode: np.ndarray, rows: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """(len(rows), k) random segment rows from demonstrations other than each row's own."""
    n = len(episode)
    out = rng.integers(0, n, size=(len(rows), k))
    for _ in range(8):  # redraw the few that hit their own demonstration
        bad = episode[out] == episode[rows][:, None]
        if not bad.any():
            break
        out[bad] = rng.integers(0, n, size=int(bad.sum()))
    return out


def load_head(ctx: StageContext) -> tuple[dict[str, Any], ActionHead]:
    payload = checkpoint.load(ctx.stage_dir("pretrain") / "head.pt")
    dims = payload["dims"]
    head = ActionHead(HeadSpec.model_validate(payload["head"]), feature_dim=dims["feature"], state_dim=dims["state"],
                      action_dim=dims["action"])
    head.load_state_dict(payload["state"])
    return payload, head


def fit_method(ctx: StageContext, method: MethodSpec, index: int) -> dict[str, Any]:
    spec, store = ctx.spec, ctx.store
    if not NAME.match(method.name):
        raise RavlaError(f"method name '{method.name}' must match {NAME.pattern}", where=f"methods[{index}].name")
    rid, _ = method_retriever(spec, method)
    buf = store.read_buffer(buffer_name("train", rid))
    ctx.check_no_leak(set(np.unique(buf.task.astype(str)).tolist()))
    stats = read_stats(store.manifest())
    norm_s, norm_a = Normalizer(stats["state"]), Normalizer(stats["action"])
    if buf.attrs.get("normalization") is not None:
        check_stats(stats, buf.attrs["normalization"], where=f"buffer {buffer_name('train', rid)}")
    table = ContextTable(buf, norm_s, norm_a)
    grounding: Grounding = registry().build("grounding", method.grounding)
    head_ckpt, head = load_head(ctx)
    out: dict[str, Any] = {"grounding": method.grounding.kind, "k": grounding.k, "retriever": rid,
                           "adherence": method.adherence is not None}
    if not grounding.uses_context and method.adherence is None:
        out["reused"] = "pretrain"  # the Vanilla VLA is the pretrained pair itself
        summary: dict[str, Any] = {"steps": 0}
    else:
        k = max(grounding.k, 1)
        ids, scores = retrieve_excluding_own(spec.index, buf.keys, table.episode, k)
        have = ids >= 0
        out["context_found"] = float(have.all(axis=1).mean())
        rng = np.random.default_rng(spec.seed + 1 + index)
        query = table.keys

        def step(rows: np.ndarray, gen: torch.Generator) -> dict[str, torch.Tensor]:
            f = table.features[rows]
            batch = Batch(f, feature_mask(f), table.states[rows], table.chunks[rows], table.mask[rows])
            c = table.gather(ids[rows], query[rows]) if grounding.uses_context else None
            rc = table.gather(random_other(table.episode, rows, k, rng), query[rows]) if method.adherence else None
            return head_loss(head, grounding, batch, c, rc, method.adherence, generator=gen)

        head.train()
        summary = train(head.parameters(), spec.fit_policy, len(table), step, seed=spec.seed + index,
                        progress=ctx.progress, desc=f"fit-policy {method.name}")
        head.eval()
    resolved = spec.resolved()["methods"][index]
    checkpoint.save(ctx.dir / f"{method.name}.pt", {
        "method": resolved, "grounding": method.grounding.dump(), "head": head_ckpt["head"], "dims": head_ckpt["dims"],
        "state": head.state_dict(), "retriever_id": rid, "index": spec.index.dump(),
        "normalization": stats, "embodiment": head_ckpt["embodiment"], "spec_hash": checkpoint.spec_hash(spec),
        "stage_hash": spec.section_hash("seed", "segments", "index", "methods", "head", "fit_policy"),
        "train_buffer": buffer_name("train", rid),
    })
    return {**out, **summary}


def run(ctx: StageContext) -> dict[str, Any]:
    spec = ctx.spec
    torch.set_num_threads(spec.fit_policy.threads)
    torch.manual_seed(spec.seed)
    ctx.check_no_leak(ctx.tasks("train"))
    if not spec.methods:
        raise RavlaError("no methods to train; add entries to 'methods'", where="methods")
    return {m.name: fit_method(ctx, m, i) for i, m in enumerate(spec.methods)}
