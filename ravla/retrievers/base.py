"""The retriever R: observation → key z for cosine top-K search (sec. 3.1).

A retriever embeds the backbone's *input tokens* (``TokenBatch``); one that needs raw pixels
instead (``siglip2``) says so with ``needs_images`` and receives ``images`` too. Keys are unit
vectors, so cosine similarity is a dot product and ℓ2 distance is ``sqrt(2 − 2·cos)``.

A trainable retriever owns its training objective, ``alignment_loss`` (sec. 3.2): fit-retriever
embeds both sides of a batch of DTW-aligned pairs and minimises it.

Built as ``Retriever(options, token_dim=E, cameras=[...])``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from torch import Tensor, nn

from ravla.backbones.base import TokenBatch
from ravla.retrievers.alignment import info_nce

TAU = 0.01  # InfoNCE temperature of the behavioural alignment loss (appendix E)


class Retriever(nn.Module, ABC):
    dim: int  # key width (512 for action-aware, appendix E)
    trainable: bool = False  # True: fit-retriever trains it with the behavioural alignment loss
    needs_images: bool = False  # True: embed() reads ``images`` instead of tokens

    @abstractmethod
    def embed(self, tokens: TokenBatch, images: dict[str, Tensor] | None = None) -> Tensor:
        """TokenBatch (B, N, E) [+ images {camera: uint8 (B, H, W, 3)}] → z (B, dim), unit ℓ2 norm."""

    def alignment_loss(self, za: Tensor, zb: Tensor) -> Tensor:
        """The behavioural alignment loss of B aligned pairs' keys za[i] ~ zb[i], (B, dim) each →
        scalar; every other key of the batch is a negative (under torchrun the keys of every
        process's pairs). Default: InfoNCE at τ = 0.01 (sec. 3.2, appendix E)."""
        return info_nce(za, zb, TAU)


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """(B, N, C), (B, N) bool → (B, C): mean over the real tokens."""
    w = mask.to(x.dtype)[..., None]
    return (x * w).sum(1) / w.sum(1).clamp_min(1.0)
