"""The server's side of the wire: the screening of requests against the policy's metadata.

The wire itself -- msgpack frames, openpi's numpy encoding, openpi's bare form and ravla's
envelope, the metadata frame on connect -- is ``ravla_client.protocol`` (numpy and msgpack only,
what a robot computer installs); its names are re-exported here, so ``ravla.serve.protocol.pack``
and the rest go on working. What is below checks a decoded request before the model sees it:
shapes and dtypes against the metadata, values against the store's statistics, the instruction's
size, the chunk's finiteness, and the request sizes an observation spec allows.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ravla_client.protocol import (
    MAX_REQUEST_BYTES,
    REQUESTS,
    DecodeLimits,
    ProtocolError,
    blank_observation,
    image_hw,
    is_envelope,
    metadata_hash,
    pack,
    unpack,
)

__all__ = [
    "MAX_REQUEST_BYTES",
    "REQUESTS",
    "DecodeLimits",
    "ProtocolError",
    "blank_observation",
    "is_envelope",
    "metadata_hash",
    "pack",
    "unpack",
    "check_instruction",
    "check_range",
    "check_finite_chunk",
    "request_limits",
    "decode_limits",
    "check_observation",
    "check_episode",
]

# an instruction is a sentence: capped before anything tokenises it (a 34 MiB one took 30-40 s)
MAX_INSTRUCTION_BYTES = 1024
MAX_INSTRUCTION_WORDS = 128
# a value this many standard deviations from the store's mean is garbage, not an observation: a
# state of 3e38 gave all-NaN chunks; generous, so that no real reading is ever refused
MAX_SIGMA = 1e3
MIN_SCREEN_STD = 1e-2  # so a near-constant dimension may still move by MAX_SIGMA * 0.01 = 10 units
MAX_DEMO_STEPS = 2000  # the longest add_demo episode (its encoding runs where inferences wait)


# -- validation against the policy's metadata --------------------------------------------------------


def check_instruction(
    text: Any,
    *,
    max_bytes: int = MAX_INSTRUCTION_BYTES,
    max_words: int = MAX_INSTRUCTION_WORDS,
    name: str = "obs.instruction",
) -> None:
    """A string of at most ``max_bytes`` UTF-8 bytes and ``max_words`` words, checked before tokenising."""
    if not isinstance(text, str):
        raise ProtocolError(f"{name} must be a string")
    huge = len(text) > 4 * max_bytes  # surely over: do not even encode it
    n = len(text) if huge else len(text.encode("utf-8", "surrogatepass"))
    if n > max_bytes:
        raise ProtocolError(
            f"{name} is {'at least ' if huge else ''}{n} bytes; the limit is {max_bytes} (an instruction is a sentence)"
        )
    words = len(text.split())
    if words > max_words:
        raise ProtocolError(f"{name} has {words} words; the limit is {max_words}")


def check_range(name: str, x: np.ndarray, stats: Any, max_sigma: float | None) -> None:
    """Values of ``x`` (..., D) within ``max_sigma`` standard deviations of the store's mean, per dimension.

    ``stats`` is the policy's ``normalization`` entry (``{"mean", "std", ...}``). A standard deviation
    counts as at least ``MIN_SCREEN_STD``: a dimension the training data barely moved (a gripper that
    never closed in the train tasks) may move by ``max_sigma * MIN_SCREEN_STD`` units in a new task's
    demonstration without being refused. Missing statistics check nothing.
    """
    if max_sigma is None or not isinstance(stats, dict) or "mean" not in stats or "std" not in stats:
        return
    mean, std = np.asarray(stats["mean"], np.float64), np.asarray(stats["std"], np.float64)
    if mean.shape != x.shape[-1:] or std.shape != mean.shape:
        return  # a shape mismatch is named by the shape checks
    scale = np.maximum(std, MIN_SCREEN_STD)
    z = np.abs((np.asarray(x, np.float64) - mean) / scale)
    if (z > max_sigma).any():
        where = tuple(int(i) for i in np.argwhere(z > max_sigma)[0])
        d = where[-1]
        raise ProtocolError(
            f"{name}{list(where)} = {float(np.asarray(x)[where]):.4g} is {float(z[where]):.3g} "
            f"standard deviations from the store's mean {float(mean[d]):.4g} (std {float(std[d]):.3g}); "
            f"the limit is {max_sigma:g} (server option max_sigma)"
        )


def check_finite_chunk(result: Any) -> Any:
    """An inference result whose ``actions`` are all finite; a non-finite chunk is an error, never sent."""
    actions = result.get("actions") if isinstance(result, dict) else None
    if actions is None:
        return result
    a = np.asarray(actions)
    if a.dtype.kind not in "iuf":
        raise ProtocolError(f"the policy returned actions of dtype {a.dtype}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        bad = int((~np.isfinite(a)).sum())
        raise ProtocolError(
            f"the policy returned a non-finite action chunk ({bad} of {a.size} values NaN/inf); "
            "refused rather than sent (is the observation far outside the training data?)"
        )
    return result


def request_limits(
    metadata: dict[str, Any],
    *,
    add_demo: bool,
    max_demo_steps: int = MAX_DEMO_STEPS,
    max_instruction_bytes: int = MAX_INSTRUCTION_BYTES,
) -> tuple[int, int]:
    """(infer, any request) limits in bytes, sized to the observation spec; MAX_REQUEST_BYTES without one."""
    hw, cams = image_hw(metadata), metadata.get("cameras")
    if hw is None or cams is None or metadata.get("state_dim") is None:
        return MAX_REQUEST_BYTES, MAX_REQUEST_BYTES
    step = len(cams) * hw[0] * hw[1] * 3 + 8 * (
        int(metadata.get("state_dim") or 0) + int(metadata.get("action_dim") or 0)
    )
    infer = step + 4 * max_instruction_bytes + 64 * 1024  # msgpack framing, a few extra fields
    demo = max_demo_steps * step + 64 * 1024 if add_demo else 0
    return infer, min(max(infer, demo), MAX_REQUEST_BYTES)


def decode_limits(
    metadata: dict[str, Any],
    *,
    add_demo: bool,
    max_request_bytes: int,
    max_infer_bytes: int,
    max_demo_steps: int = MAX_DEMO_STEPS,
    max_instruction_bytes: int = MAX_INSTRUCTION_BYTES,
) -> DecodeLimits:
    """What decoding one request may cost, sized to the observation spec; msgpack checks each
    container's and string's length in its header, before building it (``DecodeLimits``).

    A request's maps are few and small (the envelope, the observation or episode, one key per
    camera, an array's four keys, an episode's meta); its lists are arrays' shapes; its strings an
    instruction and short names; its binaries the arrays' data, at most one camera's frames of the
    longest add_demo episode (or, without add_demo, of the largest inference request).
    """
    cams = len(metadata.get("cameras") or [])
    dims = max(int(metadata.get("state_dim") or 0), int(metadata.get("action_dim") or 0))
    hw = image_hw(metadata)
    step = max(hw[0] * hw[1] * 3, 8 * dims) if hw is not None else max_request_bytes
    largest = min(max_request_bytes, max_demo_steps * step) if add_demo else max_infer_bytes
    return DecodeLimits(
        max_map_len=64 + cams,
        max_array_len=max(64, dims),
        max_str_len=4 * max_instruction_bytes,  # an instruction over max_instruction_bytes is named later
        max_bin_len=max(largest, max_infer_bytes),
        max_containers=256 + 8 * cams,  # a valid request makes about 10 + 4 per camera
    )


def check_observation(
    obs: Any,
    metadata: dict[str, Any],
    *,
    max_sigma: float | None = MAX_SIGMA,
    max_instruction_bytes: int = MAX_INSTRUCTION_BYTES,
    max_instruction_words: int = MAX_INSTRUCTION_WORDS,
) -> dict[str, Any]:
    """The observation with arrays of the policy's dtypes; ProtocolError naming the first problem."""
    if not isinstance(obs, dict):
        raise ProtocolError(f"'obs' must be a map, got {type(obs).__name__}")
    for key in ("images", "state", "instruction"):
        if key not in obs:
            raise ProtocolError(f"observation has no '{key}' (keys: {', '.join(map(str, obs))})")
    check_instruction(obs["instruction"], max_bytes=max_instruction_bytes, max_words=max_instruction_words)
    state = obs["state"]
    if not isinstance(state, np.ndarray) or state.dtype.kind not in "iuf":
        raise ProtocolError("obs.state must be a numeric array")
    want = metadata.get("state_dim")
    if want is not None and state.shape != (int(want),):
        raise ProtocolError(f"obs.state has shape {state.shape}, the policy expects ({want},)")
    if not np.isfinite(state).all():
        raise ProtocolError("obs.state has NaN/inf")
    check_range("obs.state", state, (metadata.get("normalization") or {}).get("state"), max_sigma)
    images = obs["images"]
    if not isinstance(images, dict):
        raise ProtocolError("obs.images must be a map camera -> uint8 (H, W, 3)")
    cams, hw = metadata.get("cameras"), image_hw(metadata)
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


def check_episode(
    episode: Any, metadata: dict[str, Any], *, max_sigma: float | None = MAX_SIGMA, max_steps: int = MAX_DEMO_STEPS
) -> dict[str, Any]:
    """An add_demo episode {data, meta} checked against the metadata: dims, cameras and keys exactly the
    store's, at least one segment horizon of steps, values within ``max_sigma`` of the statistics."""
    if (
        not isinstance(episode, dict)
        or not isinstance(episode.get("data"), dict)
        or not isinstance(episode.get("meta"), dict)
    ):
        raise ProtocolError("'episode' must be a map with 'data' (arrays) and 'meta' (task, instruction)")
    data, meta = episode["data"], episode["meta"]
    for key in ("task", "instruction"):
        if not isinstance(meta.get(key), str) or not meta[key]:
            raise ProtocolError(f"episode.meta.{key} must be a non-empty string")
    check_instruction(meta["instruction"], name="episode.meta.instruction")
    check_instruction(meta["task"], name="episode.meta.task")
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
    assert T is not None, "the loop above read 'action' and 'state'"
    horizon = metadata.get("horizon")
    if horizon is not None and T < int(horizon):
        raise ProtocolError(
            f"the episode has {T} step(s); a demonstration needs at least one segment horizon ({int(horizon)} steps)"
        )
    if T > max_steps:
        raise ProtocolError(f"the episode has {T} steps; the limit is {max_steps} (server option max_demo_steps)")
    cams, hw = metadata.get("cameras"), image_hw(metadata)
    if cams is not None:
        want = sorted(["action", "state", *(f"image.{c}" for c in cams)])
        if sorted(map(str, data)) != want:
            extra = sorted(set(map(str, data)) - set(want))
            missing = sorted(set(want) - set(map(str, data)))
            what = "; ".join(
                p
                for p in (
                    f"extra {', '.join(extra)}" if extra else "",
                    f"missing {', '.join(missing)}" if missing else "",
                )
                if p
            )
            raise ProtocolError(
                f"episode.data has keys {sorted(map(str, data))}, the store's episodes have {want} ({what})"
            )
    for cam in cams or []:
        img = data.get(f"image.{cam}")
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != T:
            raise ProtocolError(f"episode.data.image.{cam} must be uint8 ({T}, H, W, 3)")
        if hw is not None and img.shape[1:3] != hw:
            raise ProtocolError(f"episode.data.image.{cam} is {img.shape[1:3]}, the policy expects {hw}")
    norm = metadata.get("normalization") or {}
    for key in dims:
        check_range(f"episode.data.{key}", data[key], norm.get(key), max_sigma)
    out = {k: (v.astype(np.float32) if k in dims else v) for k, v in data.items()}
    return {"data": out, "meta": dict(meta)}
