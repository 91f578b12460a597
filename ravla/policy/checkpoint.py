"""Checkpoints of the training stages: safetensors weights, everything else JSON, nothing pickled.

A checkpoint is one ``<name>.safetensors`` file: the tensors of its payload (state dicts, at any
depth), and in the header's metadata the rest of the payload as JSON plus the hash of the whole
(``ravla.store.artifacts``: the format and how a file checks itself without torch). Every
checkpoint carries the normalisation statistics it was trained with, the hash of the spec that
made it (``spec_hash``: sha256 of the fully resolved spec; ``stage_hash``: of the sections its
stage depends on) and ``inputs``: the hashes of the files, buffers and episodes it was made from.
A file of the old pickled format is refused with the stage to re-run.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from ravla.errors import RavlaError
from ravla.spec import Spec
from ravla.store import artifacts
from ravla.store.artifacts import EXT, FORMAT, file_sha256  # noqa: F401  (re-exported)

_TENSOR, _ARRAY = "__tensor__", "__ndarray__"


def spec_hash(spec: Spec) -> str:
    return hashlib.sha256(json.dumps(spec.resolved(), sort_keys=True).encode()).hexdigest()


def path(d: Path, name: str) -> Path:
    """The checkpoint ``name`` of stage directory ``d``."""
    return Path(d) / f"{name}{EXT}"


def _split(obj: Any, key: str, tensors: dict[str, torch.Tensor]) -> Any:
    """The payload as JSON-able data, its tensors moved to ``tensors`` under their path."""
    if isinstance(obj, torch.Tensor):
        tensors[key] = obj.detach().to("cpu").contiguous().clone()
        return {_TENSOR: key}
    if isinstance(obj, np.ndarray):
        tensors[key] = torch.from_numpy(np.ascontiguousarray(obj).copy())
        return {_ARRAY: key}
    if isinstance(obj, dict):
        return {str(k): _split(v, f"{key}/{k}", tensors) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_split(v, f"{key}/{i}", tensors) for i, v in enumerate(obj)]
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    raise TypeError(f"a checkpoint holds tensors and JSON values, not {type(obj).__name__} (at {key})")


def _join(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {_TENSOR}:
            return tensors[obj[_TENSOR]]
        if set(obj) == {_ARRAY}:
            return tensors[obj[_ARRAY]].cpu().numpy()
        return {k: _join(v, tensors) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join(v, tensors) for v in obj]
    return obj


def encode(payload: dict[str, Any]) -> bytes:
    """A checkpoint file's bytes."""
    from safetensors.torch import save

    tensors: dict[str, torch.Tensor] = {}
    plain = _split({"format": FORMAT, **payload}, "", tensors)
    text = json.dumps(plain, sort_keys=True, allow_nan=True)
    bare = save(tensors)  # the tensors' bytes as the file will hold them, for the content hash
    header, start = artifacts.split_file(bare, "checkpoint")
    digest = artifacts.content_sha256(text, bare, header, start)
    data = save(tensors, metadata={"format": FORMAT, "payload": text, "content_sha256": digest})
    return _canonical(data)


def _canonical(data: bytes) -> bytes:
    """The file with its header's keys in sorted order: safetensors writes the metadata entries in
    hash-map order, which differs between processes, so the same checkpoint would have other bytes
    (and a re-run stage another outputs digest). The offsets are into the data section: unchanged."""
    header, start = artifacts.split_file(data, "checkpoint")
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-(8 + len(text)) % 8)  # the data section stays 8-byte aligned, as safetensors keeps it
    return len(text).to_bytes(8, "little") + text + data[start:]


def save(path: Path, payload: dict[str, Any]) -> str:
    """Write a checkpoint atomically (temporary file + rename); returns its file's sha256."""
    path = Path(path)
    data = encode(payload)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RavlaError(
            f"cannot write ({exc.strerror or exc}; is the store read-only or the disk full?)", where=str(path)
        ) from None
    return artifacts.bytes_sha256(data)


class Loaded(NamedTuple):
    payload: dict[str, Any]
    sha256: str  # of the file's bytes, as read


def read(path: Path, map_location: Any = "cpu") -> Loaded:
    """A checkpoint, checked against its own hash (a torn, foreign or changed file is a RavlaError);
    its tensors on ``map_location``."""
    from safetensors.torch import load as load_bytes

    path = Path(path)
    if not path.is_file():
        artifacts.read_header(path)  # names the old format or a missing file
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RavlaError(f"cannot read ({exc.strerror or exc})", where=str(path)) from None
    plain = artifacts.read_header(path, data)
    try:
        tensors = load_bytes(data)
        if str(map_location) != "cpu":
            tensors = {k: v.to(map_location) for k, v in tensors.items()}
        payload = _join(plain, tensors)
    except Exception as exc:  # safetensors refuses what the header check let through
        raise RavlaError(f"unreadable checkpoint ({type(exc).__name__})", where=str(path)) from None
    return Loaded(payload, artifacts.bytes_sha256(data))


def load(path: Path, map_location: Any = "cpu") -> dict[str, Any]:
    return read(path, map_location).payload


def read_checked(path: Path, map_location: Any = "cpu", *, required: bool = True) -> Loaded:
    """:func:`read`, and the file must be what its stage's manifest recorded (``required``: refused
    where there is none; ``store.durable`` says whether a store's stages always write one)."""
    got = read(path, map_location)
    artifacts.check_listed(path, got.sha256, required=required)
    return got


def input_key(path: Path) -> str:
    """How a checkpoint names an input file: ``<stage>/<file>``."""
    path = Path(path)
    return f"{path.parent.name}/{path.name}"


# -- the parts, saved with their plugin kind and options, rebuilt through the registry -----------


def plugin_payload(group: str, kind: str, module: Any, **extra: Any) -> dict[str, Any]:
    return {
        "group": group,
        "kind": kind,
        "options": module.options.model_dump(mode="json"),
        "state": module.state_dict(),
        **extra,
    }


def build_plugin(payload: dict[str, Any], **context: Any) -> Any:
    """Rebuild a backbone / retriever saved by :func:`plugin_payload`, weights loaded, in eval mode."""
    from ravla.registry import registry

    cls = registry().get(payload["group"], payload["kind"])
    module = cls(cls.Options.model_validate(payload["options"]), **context)
    module.load_state_dict(payload["state"])
    return module.eval()
