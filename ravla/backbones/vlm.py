"""``vlm``: a frozen pretrained vision-language model as f_φ, the way GR00T N1.5 reads its VLM.

The model is a SmolVLM (the SmolVLM / SmolVLM2 family of ``transformers``: a SigLIP-style vision
encoder, a pixel-shuffle connector, a Llama-style language model). For each camera the image is
resized to the vision encoder's size, normalised, encoded and projected by the connector into the
language model's width; the instruction is tokenised and embedded by the language model's own
embedding table. Those are the **input tokens** (E = the LM's hidden size; the retriever reads
them). **H** is the LM's hidden state at ``layer`` over the whole sequence — by default its
middle layer, as GR00T N1.5 takes layer 12 of Eagle's LLM — with padding rows zeroed.

Nothing of the VLM is trained, in ``pretrain`` or later (the paper keeps its 3B VLM frozen), and
none of it is written into the store: checkpoints keep the options (where the weights are), and
loading rebuilds the model from them. Weights come from ``model``, a local directory or a model
id already in the Hugging Face cache; nothing is downloaded (``local_files_only``). ``config``
builds the same architecture with random weights instead (tests, sizing); its tokenizer then
comes from ``tokenizer``.
"""

from __future__ import annotations

import os
from typing import Any

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import Tensor

from ravla.backbones.base import Backbone, TokenBatch
from ravla.errors import RavlaError
from ravla.registry import Options as _Options


class VlmBackbone(Backbone):
    _is_text: torch.Tensor  # a buffer (register_buffer)

    class Options(_Options):
        model: str | None = None  # local directory or cached model id of a SmolVLM / SmolVLM2 checkpoint
        config: dict[str, Any] | None = None  # a SmolVLMConfig's fields: random weights of that architecture
        tokenizer: str | None = None  # tokenizer directory or cached id; default: the model's own
        layer: int | None = None  # LM hidden state read as H (0 = embeddings); None: the middle layer
        text_tokens: int = Field(32, ge=2)  # instruction tokens kept, padded and masked
        image_mean: float = 0.5  # SmolVLM's image processor normalises with mean 0.5, std 0.5
        image_std: float = Field(0.5, gt=0)
        seed: int = 0  # with 'config': the random weights' seed, so every stage rebuilds the same model

    def __init__(
        self,
        options: VlmBackbone.Options | None = None,
        *,
        cameras: list[str] | tuple[str, ...],
        image_size: tuple[int, int] | None = None,
        **_: object,
    ):
        super().__init__()
        o = self.options = options or VlmBackbone.Options()
        if (o.model is None) == (o.config is None):
            raise RavlaError(
                "give exactly one of 'model' (pretrained weights) and 'config' (random weights)", where="backbone"
            )
        if not cameras:
            raise RavlaError("the vlm backbone needs at least one camera", where="backbone")
        self.cameras = list(cameras)
        self.vlm = _load_model(o).eval().requires_grad_(False)
        self.tokenizer = _load_tokenizer(o)
        cfg = self.vlm.config
        self.token_dim = self.feature_dim = int(cfg.text_config.hidden_size)
        n_layers = int(cfg.text_config.num_hidden_layers)
        self.layer = n_layers // 2 if o.layer is None else o.layer
        if not 0 <= self.layer <= n_layers:
            raise RavlaError(f"layer {self.layer} outside 0..{n_layers} of this model", where="backbone.layer")
        self.side = int(cfg.vision_config.image_size)
        patches = (self.side // int(cfg.vision_config.patch_size)) ** 2
        per_camera = patches // int(cfg.scale_factor) ** 2  # the connector's pixel shuffle
        n_img = len(self.cameras) * per_camera
        self.register_buffer(
            "_is_text",
            torch.cat([torch.zeros(n_img, dtype=torch.bool), torch.ones(o.text_tokens, dtype=torch.bool)]),
            persistent=False,
        )

    # the frozen VLM is rebuilt from the options, never saved: a checkpoint holds no VLM weights.
    # ignore[override]: nn.Module.state_dict is overloaded (destination: T); this passes every form on
    def state_dict(self, *args: Any, **kwargs: Any) -> dict[str, Any]:  # type: ignore[override]
        return {k: v for k, v in super().state_dict(*args, **kwargs).items() if not k.startswith("vlm.")}

    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        own = {k for k in super().state_dict() if not k.startswith("vlm.")}
        extra = sorted(set(state_dict) - own)
        if strict and (extra or own - set(state_dict)):
            raise RavlaError(
                f"backbone weights do not fit the vlm backbone (unexpected: {extra[:3]})", where="backbone"
            )
        return super().load_state_dict(state_dict, strict=False, assign=assign)

    def train(self, mode: bool = True) -> VlmBackbone:
        super().train(mode)
        self.vlm.eval()  # frozen: dropout and the like stay off
        return self

    def tokens(self, images: dict[str, Tensor], instructions: list[str]) -> TokenBatch:
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise RavlaError(f"observation lacks camera(s) {', '.join(missing)}; has {', '.join(images) or 'none'}")
        device = self._is_text.device
        parts = [self._image_tokens(torch.as_tensor(images[c], device=device)) for c in self.cameras]
        img = torch.cat(parts, dim=1)  # (B, cams·P, E)
        text, tmask = self._text_tokens(list(instructions), device)
        mask = torch.cat([torch.ones(img.shape[:2], dtype=torch.bool, device=device), tmask], dim=1)
        tokens = torch.cat([img, text.to(img.dtype)], dim=1) * mask[..., None]
        return TokenBatch(tokens.float(), mask, self._is_text)

    def features(self, tokens: TokenBatch) -> tuple[Tensor, Tensor]:
        lm = self.vlm.text_model
        x = tokens.tokens.to(next(lm.parameters()).dtype)
        out = lm(inputs_embeds=x, attention_mask=tokens.mask.long(), output_hidden_states=True)
        h = out.hidden_states[self.layer].float()
        return h * tokens.mask[..., None], tokens.mask

    def _image_tokens(self, frames: Tensor) -> Tensor:
        """uint8 (B, H, W, 3) → (B, P, E): vision encoder + connector, in the LM's width."""
        o = self.options
        x = frames.permute(0, 3, 1, 2).float() / 255.0
        x = F.interpolate(x, size=(self.side, self.side), mode="bilinear", align_corners=False, antialias=True)
        x = ((x - o.image_mean) / o.image_std).to(next(self.vlm.vision_model.parameters()).dtype)
        keep = torch.ones(
            x.shape[0],
            self.side // self.vlm.config.vision_config.patch_size,
            self.side // self.vlm.config.vision_config.patch_size,
            dtype=torch.bool,
            device=x.device,
        )
        # called directly, not through get_image_features, which drops all-black frames as padding
        hidden = self.vlm.vision_model(pixel_values=x, patch_attention_mask=keep).last_hidden_state
        return self.vlm.connector(hidden)

    def _text_tokens(self, instructions: list[str], device: torch.device) -> tuple[Tensor, Tensor]:
        enc = self.tokenizer(
            instructions,
            padding="max_length",
            truncation=True,
            max_length=self.options.text_tokens,
            return_tensors="pt",
        )
        ids = enc["input_ids"].to(device).clamp_max(self.vlm.config.text_config.vocab_size - 1)
        return self.vlm.get_input_embeddings()(ids), enc["attention_mask"].to(device).bool()


def _offline() -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # weights come from disk or the cache, never the network
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


def _load_model(o: VlmBackbone.Options) -> Any:  # a SmolVLMModel: config and submodules are dynamic attributes
    _offline()
    from transformers import SmolVLMConfig, SmolVLMModel

    if o.config is not None:
        try:
            with torch.random.fork_rng():
                torch.manual_seed(o.seed)
                return SmolVLMModel(SmolVLMConfig(**o.config))
        except (TypeError, ValueError) as exc:
            raise RavlaError(f"not a SmolVLM config: {exc}", where="backbone.config") from None
    try:
        return SmolVLMModel.from_pretrained(o.model, local_files_only=True)
    except (OSError, ValueError) as exc:
        raise RavlaError(
            f"cannot load a SmolVLM from '{o.model}' without downloading: {str(exc).splitlines()[0]}",
            where="backbone.model",
        ) from None


def _load_tokenizer(o: VlmBackbone.Options) -> Any:
    _offline()
    from transformers import AutoTokenizer

    source = o.tokenizer or o.model
    if source is None:
        raise RavlaError(
            "a vlm backbone built from 'config' needs 'tokenizer' (a local directory)", where="backbone.tokenizer"
        )
    try:
        return AutoTokenizer.from_pretrained(source, local_files_only=True)
    except (OSError, ValueError) as exc:
        raise RavlaError(
            f"cannot load a tokenizer from '{source}' without downloading: {str(exc).splitlines()[0]}",
            where="backbone.tokenizer",
        ) from None
