"""``tiny``: a CPU-sized backbone — convolutional patch tokens per camera + MiniLM text tokens,
fused by a small transformer.

Input tokens (what the retriever reads): for each camera a ``grid × grid`` map of patch
embeddings from a small conv stem, plus the instruction's MiniLM token embeddings projected to
the same width; text is padded to ``text_tokens`` and masked, so every observation has the same
N = cameras·grid² + text_tokens tokens and H' of every segment has the same shape.
Features H: a ``layers``-deep transformer over those tokens (padding masked; padding rows of H are
zeroed, see ``ravla.backbones.base``).

Trained once in ``pretrain`` together with a context-free action head (the Vanilla VLA), then
frozen. The MiniLM encoder itself is never trained.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from pydantic import Field, SerializerFunctionWrapHandler, model_serializer
from torch import Tensor, nn

from ravla.backbones.base import Backbone, TokenBatch
from ravla.backbones.text import TEXT_DIM, MiniLMText
from ravla.errors import RavlaError
from ravla.registry import Options as _Options
from ravla.spec import left_out


class TinyBackbone(Backbone):
    class Options(_Options):
        token_dim: int = Field(128, ge=8)  # E, width of the input tokens
        dim: int = Field(128, ge=8)  # D, width of H
        layers: int = Field(2, ge=1)  # fusion transformer depth
        heads: int = Field(4, ge=1)
        grid: int = Field(4, ge=1)  # patch tokens per side per camera
        resize: int = Field(64, ge=16)  # images are resized to resize × resize before the stem
        text_tokens: int = Field(16, ge=2)  # MiniLM tokens kept (CLS/SEP included), padded and masked
        # two coordinate channels (x, y in [-1, 1]) beside RGB at the stem's input (CoordConv): the
        # patch features can then say where in their cell something is, which average pooling loses
        coords: bool = False

        @model_serializer(mode="wrap")
        def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
            return left_out(handler(self), coords=False)  # specs written before it keep their hashes

    def __init__(
        self,
        options: TinyBackbone.Options | None = None,
        *,
        cameras: list[str] | tuple[str, ...],
        image_size: tuple[int, int] | None = None,
        **_: object,
    ):
        super().__init__()
        o = self.options = options or TinyBackbone.Options()
        if not cameras:
            raise RavlaError("the tiny backbone needs at least one camera", where="backbone")
        if o.dim % o.heads:
            raise RavlaError(f"dim ({o.dim}) must be divisible by heads ({o.heads})", where="backbone.dim")
        self.cameras = list(cameras)
        self.token_dim, self.feature_dim = o.token_dim, o.dim
        E = o.token_dim
        self.stem = nn.Sequential(
            nn.Conv2d(5 if o.coords else 3, 32, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(64, E, 3, stride=2, padding=1),
        )
        self.cam_emb = nn.Parameter(torch.zeros(len(self.cameras), 1, E))
        self.patch_pos = nn.Parameter(torch.randn(1, o.grid * o.grid, E) * 0.02)
        self.text_proj = nn.Linear(TEXT_DIM, E)
        self.text_pos = nn.Parameter(torch.randn(1, o.text_tokens, E) * 0.02)
        self.in_proj = nn.Linear(E, o.dim)
        layer = nn.TransformerEncoderLayer(
            o.dim, o.heads, 2 * o.dim, dropout=0.0, batch_first=True, norm_first=True, activation="gelu"
        )
        self.fusion = nn.TransformerEncoder(layer, o.layers, enable_nested_tensor=False)
        self.out_norm = nn.LayerNorm(o.dim)
        n_img = len(self.cameras) * o.grid * o.grid
        self.register_buffer(
            "_is_text",
            torch.cat([torch.zeros(n_img, dtype=torch.bool), torch.ones(o.text_tokens, dtype=torch.bool)]),
            persistent=False,
        )

    _is_text: torch.Tensor  # a buffer (register_buffer)

    @property
    def n_tokens(self) -> int:
        return int(self._is_text.numel())

    def prepare(self) -> None:
        MiniLMText.shared().embed("", self.options.text_tokens)

    def _text(self, instructions: list[str]) -> tuple[Tensor, Tensor]:
        o = self.options
        enc = MiniLMText.shared()
        emb = torch.zeros(len(instructions), o.text_tokens, TEXT_DIM)
        mask = torch.zeros(len(instructions), o.text_tokens, dtype=torch.bool)
        for i, text in enumerate(instructions):
            e = enc.embed(text, o.text_tokens)
            emb[i, : e.shape[0]] = e
            mask[i, : e.shape[0]] = True
        return emb, mask

    def tokens(self, images: dict[str, Tensor], instructions: list[str]) -> TokenBatch:
        o = self.options
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise RavlaError(f"observation lacks camera(s) {', '.join(missing)}; has {', '.join(images) or 'none'}")
        patches = []
        for c, cam in enumerate(self.cameras):
            x = (
                torch.as_tensor(images[cam], device=self.cam_emb.device).permute(0, 3, 1, 2).float() / 255.0
            )  # (B, 3, H, W)
            x = F.interpolate(x, size=(o.resize, o.resize), mode="bilinear", align_corners=False, antialias=True)
            x = x * 2.0 - 1.0
            if o.coords:
                x = torch.cat([x, _coords(x)], dim=1)  # (B, 5, H, W)
            f = F.adaptive_avg_pool2d(self.stem(x), o.grid)  # (B, E, g, g)
            patches.append(f.flatten(2).transpose(1, 2) + self.patch_pos + self.cam_emb[c])  # (B, g², E)
        img = torch.cat(patches, dim=1)  # (B, cams·g², E)
        text, tmask = self._text(list(instructions))
        text, tmask = text.to(img.device), tmask.to(img.device)
        txt = self.text_proj(text.to(img.dtype)) + self.text_pos  # (B, text_tokens, E)
        mask = torch.cat([torch.ones(img.shape[:2], dtype=torch.bool, device=img.device), tmask], dim=1)
        tokens = torch.cat([img, txt], dim=1) * mask[..., None]
        return TokenBatch(tokens, mask, self._is_text)

    def features(self, tokens: TokenBatch) -> tuple[Tensor, Tensor]:
        x = self.in_proj(tokens.tokens)
        h = self.out_norm(self.fusion(x, src_key_padding_mask=~tokens.mask))
        return h * tokens.mask[..., None], tokens.mask


def _coords(x: Tensor) -> Tensor:
    """(B, 2, H, W): each pixel's column and row, from -1 to 1, for images ``x`` (B, C, H, W)."""
    b, _, h, w = x.shape
    ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
    xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=0)  # (2, H, W): x then y
    return grid.expand(b, -1, -1, -1)
