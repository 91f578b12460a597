"""Checkpoints of the training stages: weights plus what is needed to rebuild and to trust them.

Every checkpoint carries the normalisation statistics it was trained with and the hash of the
spec that made it (``spec_hash``: sha256 of the fully resolved spec; ``stage_hash``: of the
sections its stage depends on).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from ravla.errors import RavlaError
from ravla.spec import Spec

FORMAT = "ravla-checkpoint/1"


def spec_hash(spec: Spec) -> str:
    return hashlib.sha256(json.dumps(spec.resolved(), sort_keys=True).encode()).hexdigest()


def save(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"format": FORMAT, **payload}, tmp)
    tmp.replace(path)


def load(path: Path, map_location: Any = "cpu") -> dict[str, Any]:
    if not path.is_file():
        raise RavlaError("checkpoint not found (run ravla compose first)", where=str(path))
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # a torn or foreign file
        raise RavlaError(f"unreadable checkpoint ({type(exc).__name__})", where=str(path)) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise RavlaError(f"not a {FORMAT} file", where=str(path))
    return ckpt


# -- the parts, saved with their plugin kind and options, rebuilt through the registry -----------

def plugin_payload(group: str, kind: str, module: torch.nn.Module, **extra: Any) -> dict[str, Any]:
    return {"group": group, "kind": kind, "options": module.options.model_dump(mode="json"),
            "state": module.state_dict(), **extra}


def build_plugin(payload: dict[str, Any], **context: Any) -> Any:
    """Rebuild a backbone / retriever saved by :func:`plugin_payload`, weights loaded, in eval mode."""
    from ravla.registry import registry

    cls = registry().get(payload["group"], payload["kind"])
    module = cls(cls.Options.model_validate(payload["options"]), **context)
    module.load_state_dict(payload["state"])
    return module.eval()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
