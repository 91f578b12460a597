"""Real writer and reader processes for the crash and concurrency tests (run as scripts)."""

from __future__ import annotations

import sys
import time

import numpy as np

from ravla.data.episode import Episode, EpisodeMeta
from ravla.store.zarr_store import ZarrStore


def episode(i: int, T: int, image: int) -> Episode:
    rng = np.random.default_rng(i)
    data = {
        "action": rng.normal(size=(T, 7)).astype(np.float32),
        "state": rng.normal(size=(T, 13)).astype(np.float32),
        "image.agentview": rng.integers(0, 255, size=(T, image, image, 3), dtype=np.uint8),
    }
    return Episode(data, EpisodeMeta(task=f"t{i % 3}", instruction="x", source="test", seed=i))


def open_store(path: str) -> ZarrStore:
    """A local store directory, or a store URL (s3://…: endpoint and credentials from AWS_* variables,
    the writer lease's length from RAVLA_TEST_LEASE_SECONDS)."""
    import os
    from pathlib import Path

    if "://" in path:
        lease = float(os.environ.get("RAVLA_TEST_LEASE_SECONDS", "60"))
        return ZarrStore(ZarrStore.Options(root=path.rsplit("/", 1)[0], lease_seconds=lease), path=path)
    p = Path(path)
    return ZarrStore(ZarrStore.Options(root=str(p.parent)), path=p)


def write(path: str, start: int, n: int, T: int, image: int, hold: float, wait: bool) -> None:
    st = open_store(path)
    with st.writer(wait=wait, timeout=60):
        print("locked", flush=True)
        time.sleep(hold)
        for i in range(start, start + n):
            print(f"begin {i}", flush=True)
            st.episodes.append(episode(i, T, image))
            print(f"committed {i}", flush=True)


def read(path: str, seconds: float) -> None:
    st = open_store(path)
    deadline = time.monotonic() + seconds
    seen = 0
    while time.monotonic() < deadline:
        st.episodes.refresh()
        n = len(st.episodes)
        for i in range(seen, n):
            if st.episodes.stored_hash(i) != st.episodes.meta(i).sha256:
                print(f"partial {i}", flush=True)
                sys.exit(1)
        seen = n
        time.sleep(0.01)
    print(f"seen {seen}", flush=True)


if __name__ == "__main__":
    cmd = sys.argv[1]
    if cmd == "write":
        write(
            sys.argv[2],
            int(sys.argv[3]),
            int(sys.argv[4]),
            int(sys.argv[5]),
            int(sys.argv[6]),
            float(sys.argv[7]),
            sys.argv[8] == "wait",
        )
    else:
        read(sys.argv[2], float(sys.argv[3]))
