"""LeRobot v3 video files, decoded and encoded with PyAV (the ``av`` package).

LeRobot keeps each camera of a video-mode dataset as MP4 files holding many episodes one after the
other (``videos/<key>/chunk-XXX/file-YYY.mp4``); an episode's frames are those at
``from_timestamp + timestamp`` of its data rows, found within a tolerance (LeRobot's own: 1e-4 s).
It encodes AV1 with SVT-AV1 by default (``yuv420p``, ``g`` 2, ``crf`` 30), h264 or hevc on request.

Decoders are chosen by name, not left to FFmpeg: its built-in ``av1`` decoder decodes only with a
hardware accelerator, so AV1 is decoded with libdav1d or libaom and, where the PyAV build has
neither, refused with the file and codec named.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from ravla.errors import RavlaError

log = logging.getLogger(__name__)

TOLERANCE_S = 1e-4  # LeRobot's tolerance_s: a frame further from its timestamp is not the frame
# decoders to try per codec, in order; FFmpeg's native "av1" needs hardware acceleration
DECODERS: dict[str, tuple[str, ...]] = {"av1": ("libdav1d", "libaom-av1")}
# encoder → the codec it writes, as LeRobot names them in info.json ("video.codec")
ENCODERS = {"libsvtav1": "av1", "libaom-av1": "av1", "libx264": "h264", "libx265": "hevc"}


def _av() -> Any:
    try:
        import av
    except ImportError:  # a dependency of ravla; missing only in a broken install
        raise RavlaError("reading or writing video needs PyAV: pip install av") from None
    logging.getLogger("libav").setLevel(logging.ERROR)
    return av


@contextlib.contextmanager
def scheduling_kept() -> Iterator[None]:
    """Run the block and put the calling thread back to the scheduling policy it had before.

    SVT-AV1, run as root, switches the thread that calls its encoder to SCHED_FIFO priority 99, and
    every thread and process started afterwards inherits it: one busy loop then owns a core and
    starves everything else, watchdogs included. Lowering a policy back needs no privilege.
    """
    if not hasattr(os, "sched_getscheduler"):  # not Linux: nothing to keep
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) != (policy, param.sched_priority):
            os.sched_setscheduler(0, policy, param)


def has_codec(name: str, mode: str) -> bool:
    """Whether this PyAV build has the encoder (mode "w") or decoder (mode "r") ``name``."""
    av = _av()
    try:
        av.codec.Codec(name, mode)
        return True
    except Exception:  # av raises UnknownCodecError, a subclass of ValueError, or its own errors
        return False


def available_encoders() -> list[str]:
    return [e for e in ENCODERS if has_codec(e, "w")]


class VideoReader:
    """One open video file; ``frames(times)`` decodes the frames at the given times (seconds)."""

    def __init__(self, path: Path, codec_hint: str | None = None):
        av = _av()
        self.path = Path(path)
        if not self.path.is_file():
            raise RavlaError("missing video file", where=str(self.path))
        try:
            self.container = av.open(str(self.path))
        except av.error.FFmpegError as exc:
            raise RavlaError(f"unreadable video file ({exc.strerror or exc})", where=str(self.path)) from None
        if not self.container.streams.video:
            self.container.close()
            raise RavlaError("the file holds no video stream", where=str(self.path))
        self.stream = self.container.streams.video[0]
        found = self.stream.codec_context
        # the codec's own name ("av1", "h264"), not that of the decoder FFmpeg picked
        self.codec = found.codec.canonical_name if found is not None else (codec_hint or "unknown")
        if found is None:
            self.container.close()
            raise RavlaError(
                f"no decoder for this video's codec ('{self.codec}' says meta/info.json): FFmpeg in "
                "this PyAV build does not know it",
                where=str(self.path),
            )
        names = [d for d in DECODERS.get(self.codec, (self.codec,)) if has_codec(d, "r")]
        if not names:
            self.container.close()
            want = " or ".join(DECODERS.get(self.codec, (self.codec,)))
            raise RavlaError(
                f"no decoder for codec '{self.codec}' in this PyAV build (it needs {want}); "
                "install an av wheel built with one",
                where=str(self.path),
            )
        self.decoder_name = names[0]
        self.ctx = av.codec.CodecContext.create(self.decoder_name, "r")
        if found.extradata:
            self.ctx.extradata = found.extradata
        self.time_base = self.stream.time_base
        self.duration = self._duration()

    def _duration(self) -> float | None:
        """The file's length in seconds (its video stream's, else the container's); None if unrecorded."""
        if self.stream.duration is not None and self.time_base is not None:
            return float(self.stream.duration * self.time_base)
        if self.container.duration is not None:
            return float(self.container.duration) / 1e6  # AV_TIME_BASE
        return None

    def close(self) -> None:
        self.container.close()

    def _decode(self, packet: Any) -> list[Any]:
        av = _av()
        try:
            return list(self.ctx.decode(packet))
        except av.error.EOFError:
            if packet is None:  # flushing a decoder that has nothing left: the end of the file, not a codec failure
                return []
            raise
        except (av.error.FFmpegError, NotImplementedError) as exc:
            raise RavlaError(
                f"cannot decode codec '{self.codec}' with {self.decoder_name} "
                f"({getattr(exc, 'strerror', None) or exc})",
                where=str(self.path),
            ) from None

    def frames(self, times: np.ndarray, *, size: tuple[int, int] | None = None) -> np.ndarray:
        """uint8 (len(times), H, W, 3): the frame within TOLERANCE_S of each time, in RGB."""
        times = np.asarray(times, dtype=np.float64)
        out: list[np.ndarray] = []
        if not len(times):
            return np.zeros((0, *(size or (0, 0)), 3), np.uint8)
        past = np.flatnonzero(times >= self.duration - TOLERANCE_S) if self.duration is not None else np.zeros(0, int)
        if len(past):  # a frame there cannot exist: say so, rather than let the decoder fail at the end of the file
            raise RavlaError(
                f"timestamp {times[past[0]]:.4f} s is past the end of the file (its duration is {self.duration:.4f} s)",
                where=str(self.path),
            )
        # seek to the keyframe at or before the first frame wanted, then decode forward
        target = max(0, int(round(times[0] / self.time_base)) - 1)
        self.container.seek(target, stream=self.stream, backward=True, any_frame=False)
        self.ctx.flush_buffers()
        j, last = 0, None
        packets = self.container.demux(self.stream)
        done = False
        while not done:
            packet = next(packets, None)
            for frame in self._decode(packet):  # None flushes the decoder at the end of the file
                if frame.pts is None:
                    continue
                t = float(frame.pts * self.time_base)
                last = t
                if j < len(times) and times[j] < t - TOLERANCE_S:
                    raise RavlaError(
                        f"no frame at {times[j]:.4f} s (the nearest decoded is {t:.4f} s; tolerance {TOLERANCE_S} s)",
                        where=str(self.path),
                    )
                if j < len(times) and abs(t - times[j]) <= TOLERANCE_S:
                    out.append(frame.to_ndarray(format="rgb24"))
                    j += 1
                if j == len(times):
                    done = True
                    break
            if packet is None:
                break
        if j < len(times):
            end = "no frames" if last is None else f"its last frame is at {last:.4f} s"
            raise RavlaError(f"the video ends before {times[j]:.4f} s ({end})", where=str(self.path))
        arr = np.stack(out)
        if size is not None and arr.shape[1:3] != tuple(size):
            raise RavlaError(
                f"frames are {arr.shape[1]}x{arr.shape[2]}, meta/info.json says {size[0]}x{size[1]}",
                where=str(self.path),
            )
        return arr


class VideoWriter:
    """One MP4 file of a camera, episodes appended one after the other at ``fps``."""

    def __init__(
        self,
        path: Path,
        *,
        fps: float,
        size: tuple[int, int],
        encoder: str = "libsvtav1",
        crf: int = 30,
        gop: int = 2,
        pix_fmt: str = "yuv420p",
    ):
        av = _av()
        if not has_codec(encoder, "w"):
            raise RavlaError(
                f"no encoder '{encoder}' in this PyAV build; available: {', '.join(available_encoders()) or 'none'}",
                where="--video-codec",
            )
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr otherwise
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.encoder, self.crf, self.gop, self.pix_fmt = encoder, crf, gop, pix_fmt
        options = {"crf": str(crf), "g": str(gop)}
        self.preset: int | None = None  # the codec's own default, as lerobot leaves it for h264 / hevc
        if encoder == "libsvtav1":
            self.preset = 12  # LeRobot's default
            options["preset"] = str(self.preset)
        if encoder == "libx265":
            options["x265-params"] = "log-level=error"
        self.container = av.open(str(self.path), "w")
        rate = Fraction(fps).limit_denominator(1001)
        with scheduling_kept():
            self.stream = self.container.add_stream(encoder, rate=rate, options=options)
        self.stream.pix_fmt = pix_fmt
        self.stream.height, self.stream.width = size
        self.stream.time_base = 1 / rate
        self.fps, self.size, self.n = fps, size, 0

    def add(self, frames: np.ndarray) -> tuple[int, int]:
        """Append frames uint8 (T, H, W, 3); the (first, end) frame numbers they got in the file."""
        av = _av()
        first = self.n
        with scheduling_kept():  # the encoder is opened on the first frame
            for f in frames:
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
                frame.pts = self.n
                self.n += 1
                for p in self.stream.encode(frame):
                    self.container.mux(p)
        return first, self.n

    def close(self) -> None:
        with scheduling_kept():
            for p in self.stream.encode():
                self.container.mux(p)
            self.container.close()

    def info(self) -> dict[str, Any]:
        """The feature's ``info`` block as lerobot (0.6 on) writes it: what the stream says, then its
        encoder settings as ``video.<field>`` (``g``, ``crf``, ``preset``, ``fast_decode``,
        ``video_backend``, ``extra_options``), then ``is_depth_map`` (not ``video.is_depth_map``)."""
        return {
            "video.height": self.size[0],
            "video.width": self.size[1],
            "video.codec": ENCODERS[self.encoder],
            "video.pix_fmt": self.pix_fmt,
            "video.fps": int(self.fps) if float(self.fps).is_integer() else self.fps,
            "video.channels": 3,
            "has_audio": False,
            "video.g": self.gop,
            "video.crf": self.crf,
            "video.preset": self.preset,
            "video.fast_decode": 0,
            "video.video_backend": "pyav",
            "video.extra_options": {},
            "is_depth_map": False,
        }
