"""The observation mapping of the server: which keys of an openpi-form request are which camera, the
state and the instruction, and what the chunk is called on the way out.

openpi's clients send flat observations named for the robot: its LIBERO example sends

    {"observation/image": (224, 224, 3) uint8, "observation/wrist_image": (224, 224, 3) uint8,
     "observation/state": (8,), "prompt": "put the bowl on the plate"}

and reads ``result["actions"]``. A map turns such a frame into ravla's observation
(``{"images": {camera: (H, W, 3) uint8}, "state": (S,), "instruction": str}``) before the checks
and the model see it, as openpi's ``LiberoInputs`` transform does on its server:

    images:      {agentview: observation/image, wrist: observation/wrist_image}   # camera: incoming key
    state:       observation/state
    instruction: prompt
    actions:     actions          # the key the chunk goes out under
    resize:      true             # frames of another size are resized (with padding) to the policy's

Without a map (:data:`RAVLA`), the frame is ravla's form, with openpi's ``prompt`` accepted for the
instruction. A map applies to openpi's bare frames only: ravla's envelope (``PolicyClient``) always
carries ravla's form, so ravla's client works against a mapped server too. A map comes from a
preset (:data:`PRESETS`: ``openpi-libero``), a YAML file of the fields above, or ``key=value``
pairs (``image.agentview=observation/image,state=observation/state,instruction=prompt``), from
``ravla serve --obs-map`` or from the bundle (``ravla export --obs-map``, kept in
``ravla-bundle.json`` ``serve.obs_map``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ravla.errors import RavlaError
from ravla_client.protocol import ProtocolError, image_hw


class ObsMap(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "custom"
    # a key holding a map camera -> image (ravla's form), or camera -> the incoming key of its image
    images: str | dict[str, str] = "images"
    state: str = "state"
    instruction: list[str] = ["instruction", "prompt"]  # the first of these keys the frame has
    actions: str = "actions"
    resize: bool = False  # frames of another size resized with padding to the policy's (as openpi's resize_with_pad)
    max_image_side: int = Field(512, ge=1, le=4096)  # the largest frame side accepted when resizing (request limits)

    def check(self, metadata: dict[str, Any], where: str = "--obs-map") -> ObsMap:
        """This map fits the policy: its cameras are exactly the policy's."""
        cams = list(metadata.get("cameras") or [])
        if isinstance(self.images, dict) and cams and sorted(self.images) != sorted(cams):
            raise RavlaError(
                f"observation map '{self.name}' names cameras {', '.join(sorted(self.images))}; the policy has "
                f"{', '.join(cams)} (give image.<camera>=<key> for each)",
                where=where,
            )
        return self

    def sizing(self, metadata: dict[str, Any]) -> dict[str, Any]:
        """The metadata the request limits are sized from: frames up to ``max_image_side`` when resizing."""
        hw = image_hw(metadata)
        if not self.resize or hw is None:
            return metadata
        return {**metadata, "image_size": [max(hw[0], self.max_image_side), max(hw[1], self.max_image_side)]}

    def apply(self, frame: Any, metadata: dict[str, Any]) -> dict[str, Any]:
        """ravla's observation from an openpi-form frame; ProtocolError naming a missing key among the sent ones."""
        if not isinstance(frame, dict):
            raise ProtocolError(f"'obs' must be a map, got {type(frame).__name__}")
        sent = ", ".join(map(str, frame)) or "none"
        via = "" if self.name == RAVLA.name else f" (observation map '{self.name}')"

        def need(key: str) -> Any:
            if key not in frame:
                raise ProtocolError(f"observation has no '{key}'{via}; keys sent: {sent}")
            return frame[key]

        if isinstance(self.images, dict):
            images = {cam: need(key) for cam, key in self.images.items()}
            names = dict(self.images)
        else:
            images = need(self.images)
            names = {}
        state = need(self.state)
        said = next((k for k in self.instruction if k in frame), None)
        if said is None:
            others = " or ".join(f"'{k}'" for k in self.instruction[1:])
            raise ProtocolError(
                f"observation has no '{self.instruction[0]}'" + (f" (nor {others})" if others else "") + f"{via}; "
                f"keys sent: {sent}"
            )
        if self.resize and isinstance(images, dict):
            hw = image_hw(metadata)
            images = {c: _fit(img, hw, names.get(c, f"images.{c}")) for c, img in images.items()}
        used = {self.state, said, *(self.images.values() if isinstance(self.images, dict) else [self.images])}
        rest = {k: v for k, v in frame.items() if k not in used}  # e.g. context_ids, passed on as sent
        return {**rest, "images": images, "state": state, "instruction": frame[said]}

    def result(self, result: dict[str, Any]) -> dict[str, Any]:
        """The inference result with the chunk under ``actions``' name."""
        if self.actions == "actions" or "actions" not in result:
            return result
        out = {k: v for k, v in result.items() if k != "actions"}
        out[self.actions] = result["actions"]
        return out

    def describe(self) -> str:
        if isinstance(self.images, dict):
            cams = ", ".join(f"{k} → {c}" for c, k in self.images.items())
        else:
            cams = f"{self.images} (camera → image)"
        return (
            f"{self.name}: {cams}, {self.state} → state, {' | '.join(self.instruction)} → instruction; "
            f"chunk as '{self.actions}'" + ("; frames resized to the policy's" if self.resize else "")
        )


RAVLA = ObsMap(name="ravla")  # ravla's own form; openpi's 'prompt' for the instruction
PRESETS: dict[str, ObsMap] = {
    # openpi's examples/libero/main.py: two 224x224 frames (rotated 180°, as ravla-libero's), the
    # 8-dim state eef_pos + axis-angle + gripper_qpos (ravla-libero's), the task's prompt; reads "actions"
    "openpi-libero": ObsMap(
        name="openpi-libero",
        images={"agentview": "observation/image", "wrist": "observation/wrist_image"},
        state="observation/state",
        instruction=["prompt"],
        actions="actions",
        resize=True,
        max_image_side=256,  # LIBERO renders 256x256; the example client sends 224x224
    ),
}


def _fit(img: Any, hw: tuple[int, int] | None, key: str) -> Any:
    """``img`` (H, W, 3) uint8 resized to ``hw`` keeping its aspect ratio, padded with black (openpi's
    ``resize_with_pad``); anything else is left to the observation checks, which name it."""
    if hw is None or not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
        if isinstance(img, np.ndarray) and img.ndim == 3 and img.shape[-1] == 3 and img.dtype != np.uint8:
            raise ProtocolError(f"{key} must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
        return img
    if img.shape[:2] == hw:
        return img
    from PIL import Image

    h, w = img.shape[:2]
    scale = min(hw[0] / h, hw[1] / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    small = np.asarray(Image.fromarray(img).resize((nw, nh), Image.Resampling.BILINEAR))
    out = np.zeros((*hw, 3), np.uint8)
    top, left = (hw[0] - nh) // 2, (hw[1] - nw) // 2
    out[top : top + nh, left : left + nw] = small
    return out


def parse(value: Any, where: str = "--obs-map") -> ObsMap:
    """A map from a preset name, a YAML file, ``key=value`` pairs, or a mapping (a bundle's record)."""
    if isinstance(value, ObsMap):
        return value
    if isinstance(value, dict):
        return _build(dict(value), where)
    text = str(value).strip()
    if text in PRESETS:
        return PRESETS[text]
    if text.endswith((".yaml", ".yml")):
        try:
            raw = yaml.safe_load(Path(text).read_text())
        except FileNotFoundError:
            raise RavlaError("no such observation map file", where=text) from None
        except (OSError, yaml.YAMLError) as exc:
            raise RavlaError(f"unreadable observation map ({type(exc).__name__})", where=text) from None
        if not isinstance(raw, dict):
            raise RavlaError("an observation map file is a mapping of images, state, instruction, …", where=text)
        return _build({"name": Path(text).stem, **raw}, text)
    if "=" in text:
        pairs: dict[str, Any] = {"name": "custom"}
        images: dict[str, str] = {}
        for pair in filter(None, (p.strip() for p in text.split(","))):
            key, eq, val = (s.strip() for s in pair.partition("="))
            if not eq or not key or not val:
                raise RavlaError(f"'{pair}' is not key=value", where=where)
            if key.startswith("image."):
                images[key[len("image.") :]] = val
            elif key == "instruction":
                pairs["instruction"] = [val]
            elif key == "resize":
                pairs["resize"] = val.lower() in ("1", "true", "yes", "on")
            else:
                pairs[key] = val
        if images:
            pairs["images"] = images
        return _build(pairs, where)
    raise RavlaError(
        f"unknown observation map '{text}'; presets: {', '.join(PRESETS)}, or a YAML file, or "
        "image.<camera>=<key>,state=<key>,instruction=<key>,actions=<key>",
        where=where,
    )


def _build(raw: dict[str, Any], where: str) -> ObsMap:
    if isinstance(raw.get("instruction"), str):
        raw["instruction"] = [raw["instruction"]]
    try:
        return ObsMap.model_validate(raw)
    except ValidationError as exc:
        e = exc.errors()[0]
        field = ".".join(map(str, e["loc"])) or "map"
        raise RavlaError(f"observation map: {field}: {e['msg']}", where=where) from None
