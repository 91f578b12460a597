"""The policy server's wire format: msgpack messages over a websocket, numpy arrays as openpi sends them.

An array travels as a map ``{"__ndarray__": True, "data": bytes, "dtype": str, "shape": [..]}``
(openpi-client's ``msgpack_numpy``); numpy scalars as ``{"__npgeneric__": True, ...}``. Only plain
dtypes (bool, ints, floats) are accepted back: no object arrays, nothing pickled.

Messages, client → server (``id`` is echoed back)::

    {"type": "infer", "id": 1, "obs": {"images": {cam: uint8 (H, W, 3)}, "state": float32 (S,), "instruction": str}}
    {"type": "reset", "id": 2}
    {"type": "metadata", "id": 3}
    {"type": "add_demo", "id": 4, "episode": {"data": {"action": (T, A), "state": (T, S), "image.<cam>": (T, H, W, 3)},
                                           "meta": {"task": str, "instruction": str, ...}}}

server → client: on connect ``{"type": "metadata", "metadata": {...}}``; then one answer per
request, ``{"id", "ok": true, "result": ..., "timing": {"server_s", "queue_s", "model_s"}}`` or
``{"id", "ok": false, "error": "one line naming what to fix"}``.

This module needs numpy and msgpack only: the robot-side client imports it.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import msgpack
import numpy as np

REQUESTS = ("infer", "reset", "metadata", "add_demo")
# a request over this closes the connection (websocket close 1009); an add_demo episode of 300 steps
# with two 96x96 cameras is about 17 MB, so the default leaves room for longer or larger ones
MAX_REQUEST_BYTES = 64 * 1024 * 1024
_DTYPES = {"bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
           "float16", "float32", "float64"}


class ProtocolError(ValueError):
    """A request that does not follow the protocol or the policy's metadata."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise ProtocolError(f"cannot send an array of dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        get = (lambda k: obj[k.encode()]) if b"__ndarray__" in obj else (lambda k: obj[k])
        dtype = np.dtype(get("dtype"))
        if dtype.name not in _DTYPES:
            raise ProtocolError(f"array dtype {dtype} is not accepted")
        shape = tuple(int(s) for s in get("shape"))
        data = get("data")
        if len(data) != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
            raise ProtocolError(f"array of shape {shape} {dtype} has {len(data)} bytes")
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()  # writable, owned by the receiver
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several types for garbage
        raise ProtocolError(f"not a msgpack message ({type(exc).__name__})") from None


def metadata_hash(metadata: dict[str, Any]) -> str:
    """sha256 of the metadata's JSON form, so a client can tell two servers' policies apart."""
    def plain(o: Any) -> Any:
        return o.tolist() if hasattr(o, "tolist") else str(o)

    return hashlib.sha256(json.dumps(metadata, sort_keys=True, default=plain).encode()).hexdigest()


# -- validation against the policy's metadata --------------------------------------------------------

def _image_hw(metadata: dict[str, Any]) -> tuple[int, int] | None:
    size = metadata.get("image_size")
    if size is None:
        return None
    return (int(size), int(size)) if isinstance(size, (int, float)) else (int(size[0]), int(size[1]))


def blank_observation(metadata: dict[str, Any]) -> dict[str, Any]:
    """An observation of the metadata's shapes (black frames, zero state), e.g. to warm a model up."""
    hw = _image_hw(metadata) or (96, 96)
    return {"images": {c: np.zeros((*hw, 3), np.uint8) for c in metadata.get("cameras") or []},
            "state": np.zeros(int(metadata.get("state_dim") or 0), np.float32), "instruction": "warm up"}


def check_observation(obs: Any, metadata: dict[str, Any]) -> dict[str, Any]:
    """The observation with arrays of the policy's dtypes; ProtocolError naming the first problem."""
    if not isinstance(obs, dict):
        raise ProtocolError(f"'obs' must be a map, got {type(obs).__name__}")
    for key in ("images", "state", "instruction"):
        if key not in obs:
            raise ProtocolError(f"observation has no '{key}' (keys: {', '.join(map(str, obs))})")
    if not isinstance(obs["instruction"], str):
        raise ProtocolError("obs.instruction must be a string")
    state = obs["state"]
    if not isinstance(state, np.ndarray) or state.dtype.kind not in "iuf":
        raise ProtocolError("obs.state must be a numeric array")
    want = metadata.get("state_dim")
    if want is not None and state.shape != (int(want),):
        raise ProtocolError(f"obs.state has shape {state.shape}, the policy expects ({want},)")
    if not np.isfinite(state).all():
        raise ProtocolError("obs.state has NaN/inf")
    images = obs["images"]
    if not isinstance(images, dict):
        raise ProtocolError("obs.images must be a map camera -> uint8 (H, W, 3)")
    cams, hw = metadata.get("cameras"), _image_hw(metadata)
    if cams is not None:
        missing = [c for c in cams if c not in images]
        extra = [c for c in images if c not in cams]
        if missing or extra:
            raise ProtocolError(f"obs.images has cameras {sorted(images)}, the policy expects {list(cams)}")
    for cam, img in images.items():
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
            got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise ProtocolError(f"obs.images.{cam} must be uint8 (H, W, 3), got {got}")
        if hw is not None and img.shape[:2] != hw:
            raise ProtocolError(f"obs.images.{cam} is {img.shape[:2]}, the policy expects {hw}")
    out = dict(obs)
    out["state"] = state.astype(np.float32)
    return out


def check_episode(episode: Any, metadata: dict[str, Any]) -> dict[str, Any]:
    """An add_demo episode {data, meta} checked against the metadata's dims and cameras."""
    if not isinstance(episode, dict) or not isinstance(episode.get("data"), dict) or not isinstance(episode.get("meta"), dict):
        raise ProtocolError("'episode' must be a map with 'data' (arrays) and 'meta' (task, instruction)")
    data, meta = episode["data"], episode["meta"]
    for key in ("task", "instruction"):
        if not isinstance(meta.get(key), str) or not meta[key]:
            raise ProtocolError(f"episode.meta.{key} must be a non-empty string")
    dims = {"action": metadata.get("action_dim"), "state": metadata.get("state_dim")}
    T = None
    for key, dim in dims.items():
        a = data.get(key)
        if not isinstance(a, np.ndarray) or a.ndim != 2 or a.dtype.kind not in "iuf":
            raise ProtocolError(f"episode.data.{key} must be a numeric (T, {dim or 'D'}) array")
        if dim is not None and a.shape[1] != int(dim):
            raise ProtocolError(f"episode.data.{key} has {a.shape[1]} dims, the policy expects {dim}")
        if not np.isfinite(a).all():
            raise ProtocolError(f"episode.data.{key} has NaN/inf")
        T = a.shape[0] if T is None else T
        if a.shape[0] != T or T == 0:
            raise ProtocolError(f"episode.data.{key} has {a.shape[0]} steps, 'action' has {T}")
    cams, hw = metadata.get("cameras"), _image_hw(metadata)
    for cam in cams or []:
        img = data.get(f"image.{cam}")
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != T:
            raise ProtocolError(f"episode.data.image.{cam} must be uint8 ({T}, H, W, 3)")
        if hw is not None and img.shape[1:3] != hw:
            raise ProtocolError(f"episode.data.image.{cam} is {img.shape[1:3]}, the policy expects {hw}")
    out = {k: (v.astype(np.float32) if k in dims else v) for k, v in data.items()}
    return {"data": out, "meta": dict(meta)}
