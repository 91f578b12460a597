"""The wire: msgpack frames over a websocket, numpy arrays encoded as openpi's ``msgpack_numpy`` does.

An array travels as a map ``{"__ndarray__": True, "data": bytes, "dtype": str, "shape": [..]}``,
a numpy scalar as ``{"__npgeneric__": True, "data": value, "dtype": str}``. Only plain dtypes
(bool, ints, floats) are decoded: no object arrays, nothing pickled.

On connect the server sends one frame: the policy's metadata map itself (action/state dims,
cameras, image size, horizon, normalisation, ``metadata_hash``, and ``server``: ravla's version,
the request types, the limits). Then each binary frame the client sends is one of two forms, told
apart by its top-level ``type`` key:

openpi's form (no ``type`` key): the frame *is* the observation, the answer is the result map::

    → {"images": {cam: uint8 (H, W, 3)}, "state": float32 (S,), "instruction": str}   # or "prompt"
    ← {"actions": float32 (h, A), ..., "server_timing": {"infer_ms", "queue_ms", "server_ms", "prev_total_ms"}}
    ← a text frame holding one line, for an error (the connection goes on)

ravla's envelope (a ``type`` key), for inference and the extensions; ``id`` is echoed back::

    → {"type": "infer", "id": 1, "obs": {...}}
    → {"type": "reset", "id": 2}
    → {"type": "metadata", "id": 3}
    → {"type": "add_demo", "id": 4, "episode": {"data": {"action": (T, A), "state": (T, S),
                                                       "image.<cam>": (T, H, W, 3)},
                                              "meta": {"task": str, "instruction": str, ...}}}
    ← {"id", "ok": true, "result": ..., "timing": {"server_s", "queue_s", "model_s"}}
    ← {"id", "ok": false, "error": "one line naming what to fix"}

A frame that is not a msgpack map (or a text frame) is answered in the envelope form.

This module needs numpy and msgpack only.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

REQUESTS = ("infer", "reset", "metadata", "add_demo")
# the most a request may ever be (websocket close 1009 past it); a server sizes its own limit to
# the policy's observation spec below this: an add_demo episode of 300 steps with two 96x96
# cameras is about 17 MB
MAX_REQUEST_BYTES = 64 * 1024 * 1024
_DTYPES = {
    "bool",
    "uint8",
    "int8",
    "uint16",
    "int16",
    "uint32",
    "int32",
    "uint64",
    "int64",
    "float16",
    "float32",
    "float64",
}


class ProtocolError(ValueError):
    """A message that does not follow the protocol or the policy's metadata."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise ProtocolError(f"cannot send an array of dtype {obj.dtype}")
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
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
        dtype = np.dtype(obj[b"dtype"])
        if dtype.name not in _DTYPES:
            raise ProtocolError(f"scalar dtype {dtype} is not accepted")
        return dtype.type(obj[b"data"])
    return obj


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


@dataclass(frozen=True)
class DecodeLimits:
    """What decoding one frame may cost, enforced as msgpack reads each header -- before it builds
    the object the header announces. A map of 11 M keys or an array of 67 M nils in a 64 MiB frame
    is refused at its first bytes rather than built on the receiver's thread for seconds.

    The lengths bound each container, ``max_containers`` how many there are (each map and array
    counts as it completes; open ones are bounded by msgpack's nesting depth), so the objects one
    frame can make are at most about ``max_containers * (2 * max_map_len + max_array_len)``, however
    many bytes it has. Strings and binaries cost a copy of their bytes, which the frame size bounds.
    """

    max_map_len: int = 64  # keys of any one map
    max_array_len: int = 64  # items of any one list (an array's shape is one)
    max_str_len: int = 4096  # bytes of any one string (an instruction, a key, a dtype)
    max_bin_len: int = MAX_REQUEST_BYTES  # bytes of any one binary (an array's data)
    max_containers: int = 1024  # maps and lists in the whole frame


_LIMIT_NAMES = {"map": "map of", "array": "list of", "str": "string of", "bin": "binary of", "ext": "extension of"}
_UNITS = {"map": "keys", "array": "items", "str": "bytes", "bin": "bytes", "ext": "bytes"}


def unpack(data: bytes, limits: DecodeLimits | None = None) -> Any:
    """A message's object; with ``limits``, a message that declares more than they allow is a
    ProtocolError before that part of it is built."""
    kwargs: dict[str, Any] = {"object_hook": _decode}
    if limits is not None:
        kwargs.update(
            _bounded_hooks(len(data), limits.max_containers),
            max_map_len=limits.max_map_len,
            max_array_len=limits.max_array_len,
            max_str_len=limits.max_str_len,
            max_bin_len=limits.max_bin_len,
            max_ext_len=0,  # no extension types on this wire
        )
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False, **kwargs)
    except ProtocolError:
        raise
    except ValueError as exc:
        m = re.fullmatch(r"(\d+) exceeds max_(\w+)_len\((\d+)\)", str(exc))
        if m is None:
            raise ProtocolError(f"not a msgpack message ({type(exc).__name__})") from None
        n, kind, limit = int(m[1]), m[2], int(m[3])
        raise ProtocolError(
            f"a message of {len(data)} bytes declares a {_LIMIT_NAMES.get(kind, kind)} {n} "
            f"{_UNITS.get(kind, 'bytes')}, over the limit of {limit}; refused before decoding it"
        ) from None
    except Exception as exc:  # msgpack raises several types for garbage
        raise ProtocolError(f"not a msgpack message ({type(exc).__name__})") from None


def _bounded_hooks(size: int, max_containers: int) -> dict[str, Any]:
    """msgpack hooks that count the maps and lists a message makes, and stop it past ``max_containers``."""
    made = 0

    def counted(obj: Any) -> Any:
        nonlocal made
        made += 1
        if made > max_containers:
            raise ProtocolError(
                f"a message of {size} bytes holds more than {max_containers} maps and lists; "
                "refused before decoding the rest"
            )
        return obj

    return {"list_hook": counted, "object_hook": lambda obj: _decode(counted(obj))}


def is_envelope(message: Any) -> bool:
    """A decoded frame in ravla's envelope form (a map with ``type``), not openpi's bare observation."""
    return isinstance(message, dict) and "type" in message


def metadata_hash(metadata: dict[str, Any]) -> str:
    """sha256 of the metadata's JSON form, so a client can tell two servers' policies apart."""

    def plain(o: Any) -> Any:
        return o.tolist() if hasattr(o, "tolist") else str(o)

    return hashlib.sha256(json.dumps(metadata, sort_keys=True, default=plain).encode()).hexdigest()


def image_hw(metadata: dict[str, Any]) -> tuple[int, int] | None:
    """The policy's (H, W) from its metadata's ``image_size`` (an int or [H, W]); None without one."""
    size = metadata.get("image_size")
    if size is None:
        return None
    return (int(size), int(size)) if isinstance(size, (int, float)) else (int(size[0]), int(size[1]))


def blank_observation(metadata: dict[str, Any]) -> dict[str, Any]:
    """An observation of the metadata's shapes (black frames, zero state), e.g. to warm a model up."""
    hw = image_hw(metadata) or (96, 96)
    return {
        "images": {c: np.zeros((*hw, 3), np.uint8) for c in metadata.get("cameras") or []},
        "state": np.zeros(int(metadata.get("state_dim") or 0), np.float32),
        "instruction": "warm up",
    }
