"""Retrieved context as the head consumes it, gathered from a buffer's arrays by segment id."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ravla.store.base import BufferData


@dataclass
class Context:
    """K segments per sample (normalised state/action units). Missing segments: valid False."""

    features: Tensor  # (B, K, T, D) H', padding rows zero
    states: Tensor  # (B, K, S) s'
    chunks: Tensor  # (B, K, h, A) A'
    chunk_mask: Tensor  # (B, K, h) bool, False past the episode's end
    valid: Tensor  # (B, K) bool, False for a missing (padded) segment
    distance: Tensor  # (B,) ℓ2 distance from the query key to the first segment's key (RICL's d)
    # the segments' backbone input tokens, for schemes that prompt the backbone with them (appendix D)
    tokens: Tensor | None = None  # (B, K, N, E), zero for a missing segment
    token_mask: Tensor | None = None  # (B, K, N) bool

    @property
    def k(self) -> int:
        return int(self.features.shape[1])

    def cat(self, other: Context) -> Context:
        """Stack two contexts along the batch (same K)."""

        def both(a: Tensor | None, b: Tensor | None) -> Tensor | None:
            return None if a is None or b is None else torch.cat([a, b])

        return Context(
            **{f: torch.cat([getattr(self, f), getattr(other, f)]) for f in REQUIRED},
            tokens=both(self.tokens, other.tokens),
            token_mask=both(self.token_mask, other.token_mask),
        )


REQUIRED = ("features", "states", "chunks", "chunk_mask", "valid", "distance")  # the fields never None


class ContextTable:
    """A buffer's values as tensors, normalised once; ``gather(ids, query)`` builds a Context."""

    def __init__(self, data: BufferData, normalize_state, normalize_action):
        self.keys = torch.as_tensor(np.asarray(data.keys, dtype=np.float32))  # (N, key_dim)
        self.features = torch.as_tensor(np.asarray(data.features, dtype=np.float32))  # (N, T, D)
        self.states = normalize_state(torch.as_tensor(np.asarray(data.states, dtype=np.float32)))  # (N, S)
        self.chunks = normalize_action(torch.as_tensor(np.asarray(data.chunks, dtype=np.float32)))  # (N, h, A)
        self.mask = torch.as_tensor(np.asarray(data.mask, dtype=bool))  # (N, h)
        self.episode = np.asarray(data.episode, dtype=np.int64)
        self.task = np.asarray(data.task)
        self.t = np.asarray(data.t, dtype=np.int64)
        self.tokens: Tensor | None = None  # (N, n_tok, E) backbone input tokens, see ``attach_tokens``
        self.token_mask: Tensor | None = None  # (N, n_tok) bool

    def attach_tokens(self, tokens: np.ndarray, mask: np.ndarray) -> None:
        """The segments' backbone input tokens (N, n_tok, E) and mask (N, n_tok), row for row."""
        if len(tokens) != len(self) or len(mask) != len(self):
            raise ValueError(f"{len(tokens)} token rows for {len(self)} segments")
        self.tokens = torch.from_numpy(np.array(tokens, dtype=np.float32))
        self.token_mask = torch.as_tensor(np.asarray(mask, dtype=bool))

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def extend(
        self,
        data: BufferData,
        normalize_state,
        normalize_action,
        tokens: Tensor | None = None,
        token_mask: Tensor | None = None,
    ) -> None:
        """Append segments (a demonstration added at test time), normalised as the rest; with their
        input tokens (n, n_tok, E) when the table keeps tokens."""
        more = ContextTable(data, normalize_state, normalize_action)
        for name in ("keys", "features", "states", "chunks", "mask"):  # all checked before any is changed
            if getattr(more, name).shape[1:] != getattr(self, name).shape[1:]:
                raise ValueError(
                    f"{name} {tuple(getattr(more, name).shape[1:])} differ from the buffer's "
                    f"{tuple(getattr(self, name).shape[1:])}"
                )
        if self.tokens is not None:
            assert self.token_mask is not None, "attach_tokens sets tokens and token_mask together"
            if tokens is None or token_mask is None:
                raise ValueError("this table keeps backbone input tokens; extend it with theirs")
            if tuple(tokens.shape[1:]) != tuple(self.tokens.shape[1:]):
                raise ValueError(
                    f"tokens {tuple(tokens.shape[1:])} differ from the buffer's {tuple(self.tokens.shape[1:])}"
                )
            self.tokens = torch.cat([self.tokens, torch.as_tensor(tokens, dtype=torch.float32)])
            self.token_mask = torch.cat([self.token_mask, torch.as_tensor(token_mask, dtype=torch.bool)])
        for name in ("keys", "features", "states", "chunks", "mask"):
            setattr(self, name, torch.cat([getattr(self, name), getattr(more, name)]))
        for name in ("episode", "task", "t"):
            setattr(self, name, np.concatenate([getattr(self, name), getattr(more, name)]))

    def gather(self, ids: np.ndarray | Tensor, query: Tensor | None = None) -> Context:
        """ids (B, K) int, −1 = missing; query (B, key_dim) keys for the distance (None: 0)."""
        ids = torch.as_tensor(np.asarray(ids), dtype=torch.long)
        valid = ids >= 0
        safe = ids.clamp_min(0)
        feats = self.features[safe] * valid[..., None, None]
        if query is None or len(self) == 0:
            dist = torch.zeros(ids.shape[0])
        else:
            dist = (query.float() - self.keys[safe[:, 0]]).norm(dim=-1)
            dist = torch.where(valid[:, 0], dist, torch.full_like(dist, float("inf")))
        tok = tmask = None
        if self.tokens is not None:
            assert self.token_mask is not None, "attach_tokens sets tokens and token_mask together"
            tok = self.tokens[safe] * valid[..., None, None]
            tmask = self.token_mask[safe] & valid[..., None]
        return Context(
            feats, self.states[safe], self.chunks[safe], self.mask[safe] & valid[..., None], valid, dist, tok, tmask
        )
