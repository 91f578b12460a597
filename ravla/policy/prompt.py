"""The backbone's prompt for RAEA and RICL (appendix D): H_t = f_φ(V_t, L, D_ret).

The current observation's input tokens (image patches + instruction, what the backbone reads
anyway) come first, unchanged; then, for each retrieved segment, best first, its own input tokens
(V', L', cached by ``encode``), one token for its state s' and h tokens for its action chunk A'.
The state and action tokens come from linear encoders into the token width E, as the paper encodes
proprioception and actions ("separate linear encoders", sec. 3.1 footnote); every retrieved token
carries a learned type embedding and an embedding of its segment's rank, so the backbone can tell
demonstration from query. The frozen backbone's ``features`` runs over the whole sequence; H_t is
its output at every position (query and demonstrations), which the head cross-attends to.

In fit-policy the prompt encoder (these embeddings) and the head are trained; the backbone is not
(frozen after pretrain, as for every method), but gradients pass through it to the encoder.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ravla.backbones.base import Backbone, TokenBatch
from ravla.policy.context import Context


def rank_code(k: int, dim: int) -> Tensor:
    """(k, dim) sinusoidal code of the ranks 1..k: any K, no table to outgrow."""
    half = dim // 2
    freqs = torch.exp(-math.log(100.0) * torch.arange(half, dtype=torch.float32) / max(half, 1))
    a = torch.arange(1, k + 1, dtype=torch.float32)[:, None] * freqs[None]
    code = torch.cat([torch.cos(a), torch.sin(a)], dim=-1)
    return torch.nn.functional.pad(code, (0, dim - code.shape[1]))


class PromptEncoder(nn.Module):
    """Retrieved segments → extra input tokens of the backbone (B, K·(N + 1 + h), E)."""

    def __init__(self, token_dim: int, state_dim: int, action_dim: int, horizon: int):
        super().__init__()
        E = self.token_dim = token_dim
        self.state = nn.Linear(state_dim, E)
        self.action = nn.Linear(action_dim, E)
        self.kind = nn.Parameter(torch.randn(3, E) * 0.02)  # V',L' / s' / A' tokens
        self.step = nn.Parameter(torch.randn(1, 1, horizon, E) * 0.02)
        self.rank = nn.Linear(E, E)

    def segments(self, ctx: Context) -> tuple[Tensor, Tensor]:
        """Context with tokens (B, K, N, E) → tokens (B, K·(N + 1 + h), E), mask (B, K·(N + 1 + h)) bool."""
        if ctx.tokens is None or ctx.token_mask is None:
            raise ValueError("this context carries no backbone input tokens (ContextTable.attach_tokens)")
        B, K, N, E = ctx.tokens.shape
        rank = self.rank(rank_code(K, E).to(self.kind.device))[None, :, None]  # (1, K, 1, E)
        obs = ctx.tokens + self.kind[0] + rank  # (B, K, N, E)
        s = (self.state(ctx.states) + self.kind[1])[:, :, None] + rank  # (B, K, 1, E)
        a = self.action(ctx.chunks) + self.step + self.kind[2] + rank  # (B, K, h, E)
        mask = torch.cat([ctx.token_mask, ctx.valid[..., None], ctx.chunk_mask & ctx.valid[..., None]], dim=2)
        tokens = torch.cat([obs, s, a], dim=2) * mask[..., None]
        return tokens.reshape(B, -1, E), mask.reshape(B, -1)

    def forward(self, query: TokenBatch, ctx: Context) -> TokenBatch:
        """The query's tokens (B, N, E) followed by the retrieved segments': TokenBatch (B, N + K·(N+1+h), E)."""
        tokens, mask = self.segments(ctx)
        K, h = ctx.k, ctx.chunks.shape[2]
        seg_text = torch.cat([query.is_text, torch.zeros(1 + h, dtype=torch.bool, device=query.is_text.device)])
        is_text = torch.cat([query.is_text, seg_text.repeat(K)])
        return TokenBatch(
            torch.cat([query.tokens, tokens.to(query.tokens.dtype)], dim=1),
            torch.cat([query.mask, mask], dim=1),
            is_text,
        )


def conditioned_features(
    backbone: Backbone, prompt: PromptEncoder | None, query: TokenBatch, ctx: Context | None
) -> tuple[Tensor, Tensor]:
    """H_t, mask: f_φ(V_t, L, D_ret) when a prompt encoder and context are given, else f_φ(V_t, L)."""
    if prompt is None or ctx is None:
        return backbone.features(query)
    return backbone.features(prompt(query, ctx))
