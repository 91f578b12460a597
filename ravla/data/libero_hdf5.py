"""LIBERO / robomimic hdf5 demonstrations.

    data/demo_<i>/actions                 (T, 7)
    data/demo_<i>/obs/agentview_rgb       (T, H, W, 3)   robomimic: obs/agentview_image
    data/demo_<i>/obs/eye_in_hand_rgb     (T, H, W, 3)   robomimic: obs/robot0_eye_in_hand_image
    data/demo_<i>/obs/ee_states           (T, 6)         robomimic: obs/robot0_eef_pos + robot0_eef_quat (→ axis-angle)
    data/demo_<i>/obs/gripper_states      (T, 2)         robomimic: obs/robot0_gripper_qpos

The task id is the file name without ``_demo.hdf5``; the instruction comes from the file's
``problem_info`` attribute (LIBERO) or is derived from the name. LIBERO renders upside down, so
images are rotated 180° (as upstream's evaluation code does) unless ``flip: false``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ravla.data.episode import IMAGE_PREFIX, Episode, EpisodeMeta, check_episode
from ravla.errors import RavlaError
from ravla.registry import Options

CAMERAS = {  # ravla camera -> candidate hdf5 keys (LIBERO first, then robomimic)
    "agentview": ("agentview_rgb", "agentview_image"),
    "wrist": ("eye_in_hand_rgb", "robot0_eye_in_hand_image"),
}
STATE = (("ee_states", "gripper_states"), ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"))


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """(T, 4) quaternions (x, y, z, w), robosuite's order → (T, 3) axis-angle."""
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    q = np.where(q[:, 3:4] < 0, -q, q)  # the rotation of angle < pi
    s = np.linalg.norm(q[:, :3], axis=1, keepdims=True)
    angle = 2 * np.arctan2(s, q[:, 3:4])
    axis = np.where(s > 1e-8, q[:, :3] / np.maximum(s, 1e-12), 0.0)
    return (axis * angle).astype(np.float32)


def task_of(path: Path) -> str:
    return path.name.removesuffix(".hdf5").removesuffix("_demo")


def _instruction(f: h5py.File, path: Path) -> str:
    info = f["data"].attrs.get("problem_info") if "data" in f else None
    if info is not None:
        try:
            text = json.loads(info).get("language_instruction")
            if text:
                return str(text).strip()
        except (json.JSONDecodeError, AttributeError):
            pass
    words = task_of(path).split("_")
    while words and (words[0].isupper() or words[0].isdigit()):  # drop "KITCHEN_SCENE3"-style prefixes
        words = words[1:]
    return " ".join(words) or task_of(path)


def read_hdf5(path: Path, *, flip: bool = True, task: str | None = None) -> Iterator[Episode]:
    path = Path(path)
    if not path.is_file():
        raise RavlaError("hdf5 file not found", where=str(path))
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise RavlaError(f"not a readable hdf5 file ({exc})", where=str(path)) from None
    with f:
        if "data" not in f:
            raise RavlaError("no 'data' group", where=str(path))
        instruction = _instruction(f, path)
        demos = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[-1]) if k.split("_")[-1].isdigit() else 0)
        for name in demos:
            where = f"{path}:data/{name}"
            try:
                ep = _demo(f["data"][name], where, path, instruction, flip, task)
            except (OSError, KeyError, TypeError, ValueError) as exc:  # a corrupt chunk, a wrong object type
                raise RavlaError(f"unreadable demo ({type(exc).__name__}: {exc})", where=where) from None
            check_episode(ep, where=where)
            yield ep


def _demo(g: Any, where: str, path: Path, instruction: str, flip: bool, task: str | None) -> Episode:
    """One demo group as an Episode (not yet checked)."""
    if "actions" not in g:
        raise RavlaError("missing 'actions'", where=where)
    if "obs" not in g:
        raise RavlaError("missing 'obs'", where=where)
    obs = g["obs"]
    data: dict[str, np.ndarray] = {"action": np.asarray(g["actions"], dtype=np.float32)}
    for keys in STATE:
        if all(k in obs for k in keys):
            parts = [np.asarray(obs[k], dtype=np.float32) for k in keys]
            T = len(data["action"])
            for k, part in zip(keys, parts, strict=True):
                if len(part) != T:
                    raise RavlaError(f"'obs/{k}' has {len(part)} steps but 'actions' has {T}", where=where)
            if "robot0_eef_quat" in keys:  # robomimic: quaternion → axis-angle, as LIBERO's ee_states
                parts[1] = quat_to_axis_angle(parts[1])
            data["state"] = np.concatenate(parts, axis=1)
            break
    else:
        raise RavlaError(
            f"missing state keys (need {' + '.join(STATE[0])} or {' + '.join(STATE[1])})", where=f"{where}/obs"
        )
    for cam, candidates in CAMERAS.items():
        key = next((k for k in candidates if k in obs), None)
        if key is None:
            raise RavlaError(f"missing camera '{cam}' (one of {', '.join(candidates)})", where=f"{where}/obs")
        img = _uint8_image(np.asarray(obs[key]), f"{where}/obs/{key}")
        data[IMAGE_PREFIX + cam] = np.ascontiguousarray(img[:, ::-1, ::-1]) if flip else img
    meta = EpisodeMeta(
        task=task or task_of(path),
        instruction=instruction,
        source="libero-hdf5",
        extra={"file": str(path), "demo": g.name.rsplit("/", 1)[-1]},
    )
    return Episode(data, meta)


def _uint8_image(img: np.ndarray, where: str) -> np.ndarray:
    """Frames as uint8 RGB. Floats in [0, 1] (some LIBERO conversions store them so) are scaled by 255
    and rounded: cast as they are they would all be 0, a black image. Any other float or integer range
    is refused, never clipped into a plausible-looking but wrong image."""
    if img.dtype == np.uint8:
        return img
    if img.dtype.kind == "f":
        if not img.size:
            return img.astype(np.uint8)
        lo, hi = float(np.min(img)), float(np.max(img))
        if not (np.isfinite(lo) and np.isfinite(hi) and lo >= 0.0 and hi <= 1.0):
            raise RavlaError(
                f"images are {img.dtype} in [{lo:g}, {hi:g}]; ravla reads uint8 (0-255) or floats in [0, 1]",
                where=where,
            )
        return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    if img.dtype.kind in "iu":
        if img.size and (int(np.min(img)) < 0 or int(np.max(img)) > 255):
            raise RavlaError(
                f"images are {img.dtype} in [{int(np.min(img))}, {int(np.max(img))}]; ravla reads 0-255",
                where=where,
            )
        return img.astype(np.uint8)
    raise RavlaError(f"images are {img.dtype}; ravla reads uint8 (0-255) or floats in [0, 1]", where=where)


class LiberoHdf5Source:
    """``source: {kind: libero-hdf5, paths: [...]}``: LIBERO/robomimic demonstration files."""

    class Options(Options):
        paths: list[str]  # hdf5 files or directories of them
        flip: bool = True  # rotate images 180°: LIBERO renders upside down

    def __init__(self, options: LiberoHdf5Source.Options, **_: Any):
        self.options = options
        self._stats: dict[str, dict[str, int]] = {}

    def files(self) -> list[Path]:
        out = []
        for p in map(Path, self.options.paths):
            if p.is_dir():
                out.extend(sorted(p.glob("*.hdf5")))
            elif p.is_file():
                out.append(p)
            else:
                raise RavlaError("no such file or directory", where=f"source.paths: {p}")
        return out

    def episodes(self, tasks: list[str], *, split: str, per_task: int, seed_base: int) -> Iterator[Episode]:
        for path in self.files():
            if task_of(path) not in tasks:
                continue
            for n, ep in enumerate(read_hdf5(path, flip=self.options.flip)):
                if per_task and n >= per_task:
                    break
                ep.meta.split = split
                self._stats.setdefault(ep.meta.task, {"kept": 0, "discarded": 0})["kept"] += 1
                yield ep

    def stats(self) -> dict[str, dict[str, int]]:
        return self._stats
