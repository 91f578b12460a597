"""``action-aware``: the retriever of RA-VLA (sec. 3.1–3.2, appendix E).

A 2-layer transformer encoder (hidden 512, 8 heads, intermediate 1024) over the backbone's input
tokens, mean-pooled over the real tokens into z (512-d), compared by cosine similarity. Trained by
``fit-retriever`` with the behavioural alignment loss (InfoNCE, τ = 0.01) on DTW-aligned pairs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import Tensor, nn

from ravla.backbones.base import TokenBatch
from ravla.errors import RavlaError
from ravla.registry import Options as _Options
from ravla.retrievers.alignment import info_nce
from ravla.retrievers.base import Retriever, masked_mean


class ActionAwareRetriever(Retriever):
    trainable = True

    class Options(_Options):
        hidden: int = Field(512, ge=8)  # appendix E
        heads: int = Field(8, ge=1)  # appendix E
        layers: int = Field(2, ge=1)  # appendix E
        intermediate: int = Field(1024, ge=8)  # appendix E
        tau: float = Field(0.01, gt=0)  # InfoNCE temperature (appendix E)
        max_tokens: int = Field(512, ge=1)  # positional table size

    def __init__(self, options: ActionAwareRetriever.Options | None = None, *, token_dim: int, **_: object):
        super().__init__()
        o = self.options = options or ActionAwareRetriever.Options()
        if o.hidden % o.heads:
            raise RavlaError(f"hidden ({o.hidden}) must be divisible by heads ({o.heads})", where="retriever.hidden")
        self.dim = o.hidden
        self.proj = nn.Linear(token_dim, o.hidden)
        self.pos = nn.Parameter(torch.randn(1, o.max_tokens, o.hidden) * 0.02)
        layer = nn.TransformerEncoderLayer(
            o.hidden, o.heads, o.intermediate, dropout=0.0, batch_first=True, norm_first=True, activation="gelu"
        )
        self.encoder = nn.TransformerEncoder(layer, o.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(o.hidden)

    def embed(self, tokens: TokenBatch, images: dict[str, Tensor] | None = None) -> Tensor:
        x = tokens.tokens
        if x.shape[1] > self.pos.shape[1]:
            raise RavlaError(
                f"{x.shape[1]} input tokens exceed retriever.max_tokens ({self.pos.shape[1]})",
                where="retriever.max_tokens",
            )
        h = self.encoder(self.proj(x) + self.pos[:, : x.shape[1]], src_key_padding_mask=~tokens.mask)
        return F.normalize(masked_mean(self.norm(h), tokens.mask), dim=-1)

    def alignment_loss(self, za: Tensor, zb: Tensor) -> Tensor:
        """InfoNCE at the options' temperature ``tau`` (0.01, appendix E)."""
        return info_nce(za, zb, self.options.tau)
