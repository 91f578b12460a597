"""``ravla buffer import | export``: move episodes between a store and LeRobot v3 / LIBERO hdf5.

An import validates every episode before it is appended (missing keys, ragged lengths, NaN/inf
are refused with the file and episode named), so a bad file leaves the store as it was but for
the episodes before the bad one, each of which was committed whole.
"""

from __future__ import annotations

from pathlib import Path

from ravla.data.lerobot import read_lerobot, write_lerobot
from ravla.data.libero_hdf5 import read_hdf5
from ravla.errors import RavlaError
from ravla.store.zarr_store import ZarrStore

FORMATS = ("lerobot", "libero-hdf5")


def _store(path: Path, *, create: bool) -> ZarrStore:
    path = Path(path)
    return ZarrStore(ZarrStore.Options(root=str(path.parent)), path=path, create=create)


def import_episodes(source: Path, store: Path, *, format: str, task: str | None = None, split: str = "train",
                    wait: bool = False) -> int:
    if format not in FORMATS:
        raise RavlaError(f"unknown format '{format}'; formats: {', '.join(FORMATS)}", where="--format")
    source = Path(source)
    if not source.exists():
        raise RavlaError("no such file or directory", where=str(source))

    def episodes():
        if format == "lerobot":
            yield from read_lerobot(source)
        else:
            files = sorted(source.glob("*.hdf5")) if source.is_dir() else [source]
            if not files:
                raise RavlaError("no .hdf5 files", where=str(source))
            for f in files:
                yield from read_hdf5(f, task=task)

    for _ in episodes():  # validate everything first: a bad file adds nothing
        pass
    st = _store(store, create=True)
    n = 0
    with st.writer(wait=wait):
        for ep in episodes():
            if task and format == "lerobot":
                ep.meta.task = task
            ep.meta.split = split
            st.episodes.append(ep)
            n += 1
    return n


def export_episodes(store: Path, dest: Path, *, format: str = "lerobot", split: str | None = None) -> int:
    if format != "lerobot":
        raise RavlaError(f"unknown export format '{format}'; formats: lerobot", where="--format")
    st = _store(store, create=False)
    idx = st.episodes.select(split=split)
    return write_lerobot([st.episodes.get(i) for i in idx], Path(dest))
