"""The composed policy: backbone + retriever + context buffer + grounding + action head.

    policy = ravla.load_policy(store, "ra-vla")            # retrieves from the 'context' buffer
    out = policy.infer({"images": {"front": img, "wrist": img2}, "state": s, "instruction": "close the drawer"})
    out["actions"]        # (h, action_dim) float32, embodiment units: the action chunk A_t
    out["segment_ids"]    # (K,) int64 rows of the buffer that were retrieved (−1: none), best first
    out["scores"]         # (K,) float32 their cosine similarity to the query key
    out["segment_tasks"], out["segment_episodes"], out["segment_t"]   # provenance of those rows
    out["distance"]       # ℓ2 distance to the nearest segment in retrieval space (RICL's d)
    out["weight"]         # RICL's interpolation weight w(d) of that segment's chunk (NaN: no blending)
    out["deviation"]      # (h,) per step, ℓ2 distance (normalised action units) between A_t and the
                          # top-1 retrieved chunk A'_1; NaN past that segment's end (absent: no context)

    policy.infer(obs, context=ids)                   # explicit context: buffer rows (K,), e.g.
    policy.infer(obs, context=policy.random_context(rng))   # random context, for S_ctx (table 3)
    policy.reset()                                   # start of an episode: re-seeds the noise
    policy.metadata()                                # action/observation spec, normalisation, horizon, spec hash
    policy.add_episode(episode)                      # a demonstration added at test time: retrievable at once

An observation may carry ``"context_ids"`` instead of the keyword (for clients over the wire).
Public attributes: ``k`` (segments retrieved, 0 for a context-free method), ``rows`` (buffer row of
each loaded segment; a ``tasks`` filter keeps a subset), ``table`` (the loaded segments' keys,
features, states, chunks, provenance), ``seed`` (what ``reset`` re-seeds the noise with).
Observations follow ``ravla.embodiment``: ``{"images": {camera: uint8 (H, W, 3)}, "state":
float32 (state_dim,), "instruction": str}``. Nothing is batched: one observation, one chunk.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from ravla.data.episode import Episode
from ravla.device import autocast
from ravla.device import to as to_device
from ravla.errors import RavlaError
from ravla.grounding.base import Grounding
from ravla.policy.context import ContextTable
from ravla.policy.head_base import ActionHead
from ravla.policy.normalize import Normalizer
from ravla.policy.prompt import PromptEncoder
from ravla.spec import PriorSpec
from ravla.store.base import BufferData

CPU = torch.device("cpu")


class Policy:
    def __init__(
        self,
        *,
        backbone: Any,
        retriever: Any,
        head: ActionHead,
        grounding: Grounding,
        table: ContextTable | None,
        index: Any,
        normalization: dict[str, Any],
        meta: dict[str, Any],
        rows: np.ndarray | None = None,
        seed: int = 0,
        steps: int | None = None,
        prior: PriorSpec | None = None,
        velocity_scale: float = 1.0,
        prompt: PromptEncoder | None = None,
        device: torch.device | None = None,
        precision: str = "fp32",
    ):
        # the models on ``device`` (load_policy puts them there); the buffer table and index stay on the CPU
        self.device, self.precision = device or torch.device("cpu"), precision
        self.backbone, self.retriever, self.head, self.grounding = backbone, retriever, head, grounding
        self.prior = grounding.prior_spec(prior)
        self.velocity_scale, self.prompt = velocity_scale, prompt
        if grounding.conditions_backbone and (prompt is None or table is None or table.tokens is None):
            raise RavlaError(
                f"method '{meta.get('method')}' prompts the backbone with retrieved segments and "
                "needs their input tokens and its prompt encoder (re-run fit-policy)",
                where="method",
            )
        self.table, self.index = table, index
        self.rows = (
            rows if rows is not None else (np.arange(len(table)) if table is not None else np.zeros(0, np.int64))
        )
        self.normalization = normalization
        self.norm_s, self.norm_a = Normalizer(normalization["state"]), Normalizer(normalization["action"])
        self._meta = meta
        self.seed, self.steps = seed, steps or head.default_steps
        self.k = grounding.k if grounding.uses_context else 0
        if self.k and (table is None or len(table) == 0):
            raise RavlaError(
                f"method '{meta.get('method')}' needs a context buffer, and its buffer is empty",
                where=str(meta.get("buffer")),
            )
        self.reset()

    def reset(self) -> None:
        self._gen = torch.Generator().manual_seed(self.seed)

    def metadata(self) -> dict[str, Any]:
        return dict(self._meta)

    def random_context(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """K buffer rows drawn uniformly (without replacement where the buffer allows): (K,) int64."""
        rng = rng or np.random.default_rng()
        n = len(self.rows)
        return self.rows[rng.choice(n, size=self.k, replace=n < self.k)].astype(np.int64)

    def _table(self) -> ContextTable:
        """The context table of a method that retrieves (``k > 0``): ``__init__`` refused one without."""
        assert self.table is not None, "a method with k > 0 has a context table"
        return self.table

    def _local(self, context: Any) -> np.ndarray:
        """Buffer rows → positions in the loaded (possibly task-filtered) table."""
        want = np.asarray(context, dtype=np.int64).reshape(-1)
        pos = {int(r): i for i, r in enumerate(self.rows)}
        missing = [int(r) for r in want if r >= 0 and int(r) not in pos]
        if missing:
            raise RavlaError(
                f"context row(s) {missing[:5]} not in the loaded buffer ({len(self.rows)} rows)", where="context"
            )
        return np.array([pos[int(r)] if r >= 0 else -1 for r in want], dtype=np.int64)

    @torch.no_grad()
    def add_episode(self, episode: Episode) -> dict[str, Any]:
        """Add a demonstration to the running buffer; the next retrieval can return its segments.

        No restart, no retraining (the paper's impact statement): the episode is sliced as the
        buffer was (horizon, stride), encoded by the frozen backbone, keyed by the retriever and
        appended to the table and the index. Its segments get new buffer rows after the existing
        ones and a new episode number. Returns ``{"segments_added", "rows", "buffer_segments"}``.
        """
        from ravla.store.memory import MemoryStore
        from ravla.store.segments import read_images, segments_of

        if not self.k:
            raise RavlaError(
                f"method '{self._meta.get('method')}' retrieves no context; it has no buffer to add to", where="method"
            )
        table = self._table()
        scratch = MemoryStore()
        with scratch.writer():
            scratch.episodes.append(episode)  # validated: keys, lengths, NaN/inf
        seg = segments_of(scratch.episodes, [0], self.head.horizon, int(self._meta.get("stride", 4)))
        images = {
            c: torch.from_numpy(a).to(self.device)
            for c, a in read_images(scratch.episodes, seg, np.arange(len(seg))).items()
        }
        with autocast(self.device, self.precision):
            tok, h, _ = self.backbone(images, seg.instruction)
            z = self.retriever.embed(tok, images if self.retriever.needs_images else None)  # (n, key_dim)
        tok, h, z = to_device(tok, CPU), h.float().cpu(), z.float().cpu()
        tokens = (tok.tokens.float(), tok.mask) if table.tokens is not None else (None, None)
        n = len(seg)
        number = int(table.episode.max()) + 1 if len(table) else 0
        data = BufferData(
            keys=z.numpy().astype(np.float32),
            features=h.numpy().astype(np.float32),
            states=seg.states,
            chunks=seg.chunks,
            mask=seg.mask,
            episode=np.full(n, number, dtype=np.int64),
            t=seg.t,
            task=seg.task,
        )
        rows = np.arange(n, dtype=np.int64) + (int(self.rows.max()) + 1 if len(self.rows) else 0)
        table.extend(data, self.norm_s, self.norm_a, *tokens)
        self.index.add(data.keys)
        self.rows = np.concatenate([self.rows, rows])
        self._meta["buffer_segments"] = int(len(self.rows))
        return {"segments_added": n, "rows": rows.tolist(), "buffer_segments": int(len(self.rows))}

    def condition(self, tok: Any, ctx: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """H_t (B, T', D) and mask the head cross-attends to: f_φ(V_t, L, D_ret) for a scheme that
        prompts the backbone with the retrieved segments (appendix D), else f_φ(V_t, L)."""
        return self.backbone.features(self.grounding.backbone_input(tok, ctx, self.prompt))

    @torch.no_grad()
    def infer(self, obs: dict[str, Any], *, context: Any = None) -> dict[str, Any]:
        t0 = time.perf_counter()
        for key in ("images", "state", "instruction"):
            if key not in obs:
                raise RavlaError(f"observation has no '{key}' (keys: {', '.join(obs)})", where="obs")
        if context is None and obs.get("context_ids") is not None:
            context = obs["context_ids"]
        images = {c: torch.as_tensor(np.asarray(v))[None].to(self.device) for c, v in obs["images"].items()}
        state = torch.as_tensor(np.asarray(obs["state"], dtype=np.float32)).reshape(1, -1)
        if state.shape[1] != self.head.state_dim:
            raise RavlaError(
                f"state has {state.shape[1]} dims, the policy expects {self.head.state_dim}", where="obs.state"
            )
        with autocast(self.device, self.precision):
            a, ctx, local, scores, t_ret = self._chunk(images, state, str(obs["instruction"]), context)
        w = self.grounding.weight(ctx)
        actions = self.norm_a.inverse(a.float().cpu())[0].numpy().astype(np.float32)  # (h, action_dim)
        valid = local[0] >= 0
        rows = np.where(valid, self.rows[np.maximum(local[0], 0)] if len(self.rows) else -1, -1).astype(np.int64)
        out: dict[str, Any] = {
            "actions": actions,
            "segment_ids": rows,
            "scores": np.asarray(scores[0], dtype=np.float32),
            "distance": float(ctx.distance[0]) if ctx is not None else float("nan"),
            "weight": float(w.reshape(-1)[0]) if w is not None else float("nan"),
            "timing": {"total_s": time.perf_counter() - t0, "retrieval_s": t_ret},
        }
        if ctx is not None and bool(ctx.valid[0, 0]):
            out["deviation"] = _deviation(a[0].float(), ctx.chunks[0, 0].float(), ctx.chunk_mask[0, 0])
        if self.table is not None and self.k:
            safe = np.maximum(local[0], 0)
            out["segment_tasks"] = [str(self.table.task[i]) if v else "" for i, v in zip(safe, valid, strict=True)]
            out["segment_episodes"] = np.where(valid, self.table.episode[safe], -1)
            out["segment_t"] = np.where(valid, self.table.t[safe], -1)
        return out

    def _chunk(self, images: dict[str, torch.Tensor], state: torch.Tensor, instruction: str, context: Any) -> tuple:
        """One chunk (normalised, on the device), its context, the local ids and scores, retrieval time."""
        tok = self.backbone.tokens(images, [instruction])
        ctx, local, scores = None, np.zeros((1, 0), np.int64), np.zeros((1, 0), np.float32)
        t_ret = 0.0
        if self.k:
            table = self._table()
            t1 = time.perf_counter()
            z = self.retriever.embed(tok, images if self.retriever.needs_images else None).float().cpu()  # (1, key_dim)
            with torch.autocast("cpu", enabled=False):  # the search and the table are fp32, on the CPU
                if context is None:
                    scores, local = self.index.search(z.numpy(), self.k)
                else:
                    local = self._local(context)[None]
                    safe = np.maximum(local, 0)
                    scores = np.where(local >= 0, (z @ table.keys[safe[0]].T).numpy(), -np.inf).astype(np.float32)
                ctx = table.gather(local, z)
            t_ret = time.perf_counter() - t1
            ctx = to_device(ctx, self.device)
        h, m = self.condition(tok, ctx)
        a = self.head.sample(
            h,
            m,
            self.norm_s(state).to(self.device),
            ctx,
            self.grounding,
            self.prior,
            steps=self.steps,
            velocity_scale=self.velocity_scale,
            generator=self._gen,
        )
        return a, ctx, local, scores, t_ret


def _deviation(chunk: torch.Tensor, retrieved: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """Per step, ‖A_t − A'_1‖₂ in normalised units (h,); NaN where the retrieved segment had ended."""
    n = min(chunk.shape[0], retrieved.shape[0])
    d = torch.full((chunk.shape[0],), float("nan"))
    step = (chunk[:n] - retrieved[:n]).norm(dim=-1).cpu()
    d[:n] = torch.where(mask[:n].cpu(), step, torch.full_like(step, float("nan")))
    return d.numpy().astype(np.float32)
