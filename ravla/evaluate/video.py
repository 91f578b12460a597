"""Rollout videos: a stack of frames → an animated GIF (pillow through imageio; no codec needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

MIN_HEIGHT = 192  # small sim renders are upscaled (nearest neighbour) so a reader can see them


def write_gif(frames: np.ndarray, path: Path, *, fps: float = 10.0, success: bool | None = None) -> Path:
    """frames: uint8 (F, H, W, 3) → ``path`` (a looping GIF at ``fps``).

    A strip under the frames shows the time elapsed (green for a success, red for a failure); it
    also keeps a still scene from collapsing into one frame, as GIF writers merge equal frames.
    """
    import imageio.v3 as iio

    frames = np.asarray(frames, dtype=np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (F, H, W, 3), got {frames.shape}")
    scale = max(1, -(-MIN_HEIGHT // frames.shape[1]))
    if scale > 1:
        frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    frames = _time_strip(frames, success)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, list(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    return path


def _time_strip(frames: np.ndarray, success: bool | None) -> np.ndarray:
    f, _, w, _ = frames.shape
    strip = np.full((f, max(4, frames.shape[1] // 32), w, 3), 40, dtype=np.uint8)
    colour = {True: (40, 200, 60), False: (220, 50, 40), None: (200, 200, 200)}[success]
    for i in range(f):
        strip[i, :, : max(1, round(w * (i + 1) / f))] = colour
    return np.concatenate([frames, strip], axis=1)
