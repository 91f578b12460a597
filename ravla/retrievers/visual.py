"""``visual``: the off-the-shelf baseline — pooled frozen input tokens, no training.

z = mean of the backbone's frozen image patch embeddings (and text token embeddings unless
``images_only``), unit-normalised. It retrieves what *looks* alike, which is the point of the
comparison with ``action-aware`` (sec. 4.4).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

from ravla.backbones.base import TokenBatch
from ravla.registry import Options as _Options
from ravla.retrievers.base import Retriever, masked_mean


class VisualRetriever(Retriever):
    class Options(_Options):
        images_only: bool = True  # pool image patch tokens only (the instruction is shared by a task's segments)

    def __init__(self, options: VisualRetriever.Options | None = None, *, token_dim: int, **_: object):
        super().__init__()
        self.options = options or VisualRetriever.Options()
        self.dim = token_dim

    def embed(self, tokens: TokenBatch, images: dict[str, Tensor] | None = None) -> Tensor:
        mask = tokens.mask & ~tokens.is_text[None] if self.options.images_only else tokens.mask
        return F.normalize(masked_mean(tokens.tokens, mask), dim=-1)
