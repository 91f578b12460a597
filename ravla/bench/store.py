"""``ravla bench store``: episode appends per second, random segment-batch reads per second, and
the time to check every episode against its content hash (what ``ravla compose`` does first:
``ravla.store.integrity``).

A batch is what training reads: for each of 256 random segments, its action chunk (h rows), the
state at its first step and that step's image from every camera. The main measurement runs on a
store of at least 10,000 segments; ``--variants`` also compares image chunking and codecs on a
smaller store, which is how the defaults were chosen.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ravla.data.episode import Episode, EpisodeMeta
from ravla.data.segments import segment_starts
from ravla.store.zarr_store import ZarrStore

CAMERAS = ("agentview", "wrist")


def synthetic_episode(i: int, T: int, size: int) -> Episode:
    """Images like a CPU render of a tabletop: smooth shading, flat regions, a moving object."""
    rng = np.random.default_rng(i)
    yy, xx = np.mgrid[0:size, 0:size]
    # shading in bands, as a lit table and wall render; flat colours compress like real frames
    base = np.stack([(yy * 255 // size) // 24 * 24, (xx * 255 // size) // 24 * 24, np.full_like(yy, 90)], -1)
    base = base.astype(np.uint8)
    data: dict[str, np.ndarray] = {
        "action": rng.normal(size=(T, 7)).astype(np.float32),
        "state": rng.normal(size=(T, 13)).astype(np.float32),
    }
    for c, cam in enumerate(CAMERAS):
        frames = np.repeat(base[None], T, 0)
        for t in range(T):
            x = (t * 2 + 7 * c + i) % (size - 12)
            frames[t, size // 3 : size // 3 + 12, x : x + 12] = (200, 40 + 60 * c, 30)
        data[f"image.{cam}"] = frames
    return Episode(data, EpisodeMeta(task=f"task-{i % 8}", instruction="bench", source="bench", seed=i))


def measure(
    root: Path,
    *,
    episodes: int,
    frames: int,
    size: int,
    batch: int,
    batches: int,
    horizon: int,
    stride: int,
    **store_options: Any,
) -> dict[str, Any]:
    st = ZarrStore(ZarrStore.Options(root=str(root), **store_options), name="bench")
    eps = [synthetic_episode(i, frames, size) for i in range(min(episodes, 16))]
    t0 = time.perf_counter()
    with st.writer():
        for i in range(episodes):
            st.episodes.append(eps[i % len(eps)])
    append_s = time.perf_counter() - t0
    ends = st.episodes.episode_ends
    starts = np.concatenate([[0], ends[:-1]])
    ep_parts, t_parts = [], []
    for e in range(len(ends)):
        s = segment_starts(int(ends[e] - starts[e]), horizon, stride)
        ep_parts.append(np.full(len(s), e))
        t_parts.append(s)
    seg_ep, seg_t = np.concatenate(ep_parts), np.concatenate(t_parts)
    n_seg = len(seg_ep)
    reader = ZarrStore(ZarrStore.Options(root=str(root), **store_options), name="bench")  # cold caches
    rng = np.random.default_rng(0)
    times = []
    for _ in range(batches):
        pick = rng.integers(0, n_seg, batch)
        first = starts[seg_ep[pick]] + seg_t[pick]
        last = ends[seg_ep[pick]] - 1
        chunk_idx = np.minimum(first[:, None] + np.arange(horizon)[None], last[:, None]).reshape(-1)
        t1 = time.perf_counter()
        reader.episodes.read("action", chunk_idx)
        reader.episodes.read("state", first)
        for cam in CAMERAS:
            reader.episodes.read(f"image.{cam}", first)
        times.append(time.perf_counter() - t1)
    # what compose does before it runs anything: the episodes checked against their hashes — the first
    # time by decoding every one (and sealing the files), then by the files' bytes, and after one more
    # append by those bytes and the one new episode decoded
    from ravla.store.integrity import SEAL, check_episodes

    disk = sum(f.stat().st_size for f in (root / "bench").rglob("*") if f.is_file())

    (root / "bench" / SEAL).unlink(missing_ok=True)
    check1 = check_episodes(reader)
    again = check_episodes(reader)
    with st.writer():
        st.episodes.append(eps[0])
    appended = check_episodes(ZarrStore(ZarrStore.Options(root=str(root), **store_options), name="bench"))
    raw = sum(a.nbytes for a in eps[0].data.values()) * episodes
    return {
        "episodes": episodes,
        "frames_per_episode": frames,
        "image_size": size,
        "segments": n_seg,
        "store_options": store_options,
        "append_episodes_per_s": round(episodes / append_s, 2),
        "append_frames_per_s": round(episodes * frames / append_s, 1),
        "batch": batch,
        "batch_read_median_ms": round(1000 * float(np.median(times)), 2),
        "batch_read_p90_ms": round(1000 * float(np.percentile(times, 90)), 2),
        "batches_per_s": round(1 / float(np.median(times)), 2),
        "segments_per_s": round(batch / float(np.median(times)), 1),
        "check_first_s": check1["seconds"],
        "check_again_s": again["seconds"],
        "check_after_append_s": appended["seconds"],
        "check_after_append_decoded": appended["decoded"],
        "disk_mb": round(disk / 2**20, 1),
        "compression_ratio": round(raw / max(disk, 1), 2),
    }
