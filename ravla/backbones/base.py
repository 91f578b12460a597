"""The frozen backbone f_φ: observation → input tokens → features H (docs/model.md).

A backbone has two halves, both exposed because two parts of the model read them:

* ``tokens(images, instructions)`` → :class:`TokenBatch`, the multimodal *input tokens* (image patch
  embeddings + text token embeddings, what a VLM feeds its LLM). The retriever reads these (sec. 3.1).
* ``features(tokens)`` → ``(H, mask)``, the fused features H_t the action head cross-attends to.

A GR00T N1.5 / Eagle plugin implements the same two methods: Eagle's vision embeddings + the LLM's
text embeddings as ``tokens``, a middle LLM layer's hidden states as ``features``.

Padding convention: rows of H that are padding are exactly zero, and :func:`feature_mask` recovers
the mask from H alone. The context buffer stores H' without a mask (``BufferData.features``), so
this is how padding survives the round trip through the store.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

from torch import Tensor, nn


@dataclass
class TokenBatch:
    """Input tokens of a batch of observations."""

    tokens: Tensor  # (B, N, E) float32
    mask: Tensor  # (B, N) bool, True where a token is real (not padding)
    is_text: Tensor  # (N,) bool, True for text-token positions, False for image patches

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    def index(self, idx: Tensor) -> TokenBatch:
        return TokenBatch(self.tokens[idx], self.mask[idx], self.is_text)


class Backbone(nn.Module, ABC):
    """f_φ. Built as ``Backbone(options, cameras=[...], image_size=(H, W))``."""

    token_dim: int  # E
    feature_dim: int  # D
    # True: the encoder that makes the tokens is never trained, in pretrain or later. pretrain then
    # computes the backbone's outputs for every training sample once (its cache) and trains only the
    # head on them — and, where the backbone has parameters that require grad (an optional fusion
    # stage, ``trains_features``), those with the head, on the cached tokens.
    frozen: bool = False
    # options that change only ``features`` (a trained fusion stage's), never ``tokens``: pretrain's
    # cache of a frozen backbone's tokens, made under other values of these, is reused
    FEATURES_ONLY: ClassVar[tuple[str, ...]] = ()

    @property
    def trains_features(self) -> bool:
        """Whether pretrain trains part of this backbone (tokens → features) with the head."""
        return any(p.requires_grad for p in self.parameters())

    @abstractmethod
    def tokens(self, images: dict[str, Tensor], instructions: list[str]) -> TokenBatch:
        """images: {camera: uint8 (B, H, W, 3)}, instructions: B strings → TokenBatch (B, N, E)."""

    @abstractmethod
    def features(self, tokens: TokenBatch) -> tuple[Tensor, Tensor]:
        """TokenBatch (B, N, E) → H (B, T, D) float32 with padding rows zeroed, mask (B, T) bool."""

    def prepare(self) -> None:
        """Load anything loaded lazily (e.g. a text encoder) now, so a policy's first call is not slow."""

    def forward(self, images: dict[str, Tensor], instructions: list[str]) -> tuple[TokenBatch, Tensor, Tensor]:
        """Both halves: (TokenBatch, H (B, T, D), mask (B, T))."""
        tok = self.tokens(images, instructions)
        h, m = self.features(tok)
        return tok, h, m


def feature_mask(features: Tensor) -> Tensor:
    """(…, T, D) → (…, T) bool: False where a feature row is exactly zero (padding)."""
    return features.abs().amax(dim=-1) > 0
