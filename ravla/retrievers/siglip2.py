"""``siglip2``: off-the-shelf SigLIP 2 image embeddings (the paper's table 1 baseline retriever).

Reads raw camera images (``needs_images``), not the backbone's tokens. Weights come from a local
path or the Hugging Face cache (``model``, loaded with ``local_files_only``: nothing is
downloaded); ``config`` instead builds a randomly initialised ``Siglip2VisionModel`` from a config
(tests, offline machines). Images are resized to ``grid·patch`` pixels and patchified with torch
in the layout ``Siglip2ImageProcessor`` produces (its own code needs torchvision, which ravla
avoids). One embedding per camera, pooled by SigLIP's attention head, averaged over cameras.
"""

from __future__ import annotations

import os
from typing import Any

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import Tensor

from ravla.backbones.base import TokenBatch
from ravla.errors import RavlaError
from ravla.registry import Options as _Options
from ravla.retrievers.base import Retriever


def patchify(images: Tensor, patch: int) -> Tensor:
    """(B, 3, H, W) float, H and W multiples of ``patch`` → (B, (H/p)·(W/p), p·p·3), row-major patches,
    channels last within a patch (as ``Siglip2ImageProcessor``)."""
    B, C, H, W = images.shape
    x = images.reshape(B, C, H // patch, patch, W // patch, patch)
    return x.permute(0, 2, 4, 3, 5, 1).reshape(B, (H // patch) * (W // patch), patch * patch * C)


class Siglip2Retriever(Retriever):
    needs_images = True

    class Options(_Options):
        model: str | None = "google/siglip2-base-patch16-naflex"  # local path or cached hub id
        config: dict[str, Any] | None = None  # Siglip2VisionConfig fields: random weights instead of `model`
        grid: int = Field(16, ge=1)  # patches per side: 16×16 = 256, SigLIP 2 naflex's default budget
        cameras: list[str] | None = None  # cameras to embed; None: all the policy has

    def __init__(
        self, options: Siglip2Retriever.Options | None = None, *, cameras: list[str] | tuple[str, ...] = (), **_: object
    ):
        super().__init__()
        o = self.options = options or Siglip2Retriever.Options()
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        from transformers import Siglip2VisionConfig, Siglip2VisionModel

        if o.config is not None:
            self.model = Siglip2VisionModel(Siglip2VisionConfig(**o.config))
        elif o.model is not None:
            try:
                self.model = Siglip2VisionModel.from_pretrained(o.model, local_files_only=True)
            except OSError:
                raise RavlaError(
                    f"SigLIP 2 weights '{o.model}' not found locally (nothing is downloaded); "
                    "set retriever.model to a local directory, or retriever.config for random weights",
                    where="retriever.model",
                ) from None
        else:
            raise RavlaError("set retriever.model (weights) or retriever.config (random weights)", where="retriever")
        self.model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        patch = self.model.config.patch_size  # typed for every vision config; SigLIP 2's is one side
        if not isinstance(patch, int):
            raise RavlaError(f"SigLIP 2 patches are square: patch_size {patch!r} is not one int", where="retriever")
        self.patch = patch
        self.cameras = list(o.cameras or cameras)
        if not self.cameras:
            raise RavlaError("siglip2 needs at least one camera", where="retriever.cameras")
        self.dim = int(self.model.config.hidden_size)

    def embed(self, tokens: TokenBatch | None, images: dict[str, Tensor] | None = None) -> Tensor:
        if images is None:
            raise RavlaError("the siglip2 retriever needs camera images")
        side = self.options.grid * self.patch
        zs = []
        for cam in self.cameras:
            if cam not in images:
                raise RavlaError(
                    f"no camera '{cam}' for siglip2; cameras: {', '.join(images)}", where="retriever.cameras"
                )
            x = torch.as_tensor(images[cam]).permute(0, 3, 1, 2).float() / 255.0
            x = F.interpolate(x, size=(side, side), mode="bilinear", align_corners=False, antialias=True)
            pv = patchify((x - 0.5) / 0.5, self.patch)  # SigLIP normalisation: mean 0.5, std 0.5
            B, n = pv.shape[:2]
            am = torch.ones(B, n, dtype=torch.long)
            shapes = torch.tensor([[self.options.grid, self.options.grid]] * B, dtype=torch.long)
            with torch.no_grad():
                out = self.model(pixel_values=pv, pixel_attention_mask=am, spatial_shapes=shapes)
            pooled = out.pooler_output if out.pooler_output is not None else out.last_hidden_state.mean(1)
            zs.append(F.normalize(pooled, dim=-1))
        return F.normalize(torch.stack(zs).mean(0), dim=-1)
