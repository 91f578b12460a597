"""The DiT of the action head: blocks alternating cross- and self-attention, AdaLN on flow time.

As GR00T N1.5's ``cross_attention_dit``: block 0, 2, 4, … cross-attend to a memory, block 1, 3, …
self-attend over the head's own tokens; each attention is preceded by an AdaLN whose scale and
shift come from the flow-time embedding. Unlike GR00T, the memory mask is honoured: padded
memory tokens get no attention weight.

Cross-attention keys/values depend only on the memory, not on the noisy actions or the flow
time, so :meth:`DiT.cache` computes them once per action chunk and every denoising step reuses
them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch.nn.functional as F
from torch import Tensor, nn

from ravla.grounding.base import Memory


class AdaLN(nn.Module):
    """LayerNorm whose scale and shift are functions of the condition (flow time)."""

    def __init__(self, dim: int, cond: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.mod = nn.Linear(cond, 2 * dim)
        nn.init.zeros_(self.mod.weight)
        nn.init.zeros_(self.mod.bias)

    def forward(self, x: Tensor, temb: Tensor) -> Tensor:  # x (B, L, C), temb (B, cond)
        scale, shift = self.mod(F.silu(temb)).chunk(2, dim=-1)
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


@dataclass
class KV:
    """Projected keys/values of one memory: k, v (B, heads, L, C/heads); mask (B, 1, 1, L) bool."""

    k: Tensor
    v: Tensor
    mask: Tensor | None

    @property
    def length(self) -> int:
        return int(self.k.shape[2])


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q = nn.Linear(dim, dim)
        self.kv_proj = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def _split(self, x: Tensor) -> Tensor:  # (B, L, C) → (B, heads, L, C/heads)
        B, L, C = x.shape
        return x.view(B, L, self.heads, C // self.heads).transpose(1, 2)

    def kv(self, memory: Tensor, mask: Tensor | None) -> KV:
        """memory (B, L, C), mask (B, L) bool → KV."""
        k, v = self.kv_proj(memory).chunk(2, dim=-1)
        return KV(self._split(k), self._split(v), None if mask is None else mask[:, None, None, :])

    def forward(self, x: Tensor, kv: KV) -> Tensor:  # x (B, Lq, C) → (B, Lq, C)
        q = self._split(self.q(x))
        o = F.scaled_dot_product_attention(
            q, kv.k, kv.v, attn_mask=kv.mask, dropout_p=self.dropout if self.training else 0.0
        )
        B, H, L, d = o.shape
        return self.out(o.transpose(1, 2).reshape(B, L, H * d))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, cross: bool, dropout: float = 0.0):
        super().__init__()
        self.cross = cross
        self.norm1 = AdaLN(dim, dim)
        self.attn = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(approximate="tanh"), nn.Linear(4 * dim, dim))

    def forward(self, x: Tensor, temb: Tensor, kv: KV | None = None) -> Tensor:
        h = self.norm1(x, temb)
        x = x + self.attn(h, kv if self.cross else self.attn.kv(h, None))
        return x + self.ff(self.norm2(x))


class DiT(nn.Module):
    """x (B, L, C) tokens, temb (B, C), one memory per cross block → (B, L, C)."""

    def __init__(self, dim: int, heads: int, layers: int, dropout: float = 0.0):
        super().__init__()
        self.blocks = nn.ModuleList(Block(dim, heads, cross=(i % 2 == 0), dropout=dropout) for i in range(layers))
        self.cross_blocks = [i for i, b in enumerate(self.blocks) if b.cross]
        self.norm_out = AdaLN(dim, dim)

    @property
    def n_cross(self) -> int:
        return len(self.cross_blocks)

    def cache(self, memories: list[Memory]) -> list[KV]:
        """One Memory per cross block (lowest first) → its projected keys/values."""
        if len(memories) != self.n_cross:
            raise ValueError(f"{len(memories)} memories for {self.n_cross} cross-attention blocks")
        blocks = cast(list[Block], list(self.blocks))
        return [blocks[i].attn.kv(m.tokens, m.mask) for i, m in zip(self.cross_blocks, memories, strict=True)]

    def forward(self, x: Tensor, temb: Tensor, kv: list[KV]) -> Tensor:
        it = iter(kv)
        for block in self.blocks:
            x = block(x, temb, next(it) if block.cross else None)
        return self.norm_out(x, temb)
