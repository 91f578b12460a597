"""Image augmentation for pretraining the backbone: a random shift (pad the edges, crop back).

A CPU-sized backbone trained on a few thousand frames learns where the objects were in those
frames rather than where they are; shifting every training image by a few pixels (DrQ, Diffusion
Policy's random crop) is the standard remedy. Only ``pretrain`` uses it, and only in training:
``encode`` and every rollout see the images as rendered.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def random_shift(images: Tensor, pad: int, generator: torch.Generator) -> Tensor:
    """Each image of ``images`` (B, H, W, C) moved by up to ``pad`` pixels in each direction.

    The border is padded by repeating the edge pixels; the output has the input's shape and dtype.
    ``pad`` 0 returns the input unchanged.
    """
    if pad <= 0:
        return images
    B, H, W, _ = images.shape
    x = images.permute(0, 3, 1, 2).float()
    x = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (B, 2), generator=generator)
    out = torch.stack([x[b, :, int(dy) : int(dy) + H, int(dx) : int(dx) + W] for b, (dy, dx) in enumerate(offsets)])
    return out.permute(0, 2, 3, 1).to(images.dtype)
