"""``ravla buffer import | export``: move episodes between a store and LeRobot v3 / LIBERO hdf5.

An import is all-or-nothing and idempotent:

- the whole dataset is read and validated before the first write: every episode (missing keys,
  ragged lengths, NaN/inf, shapes against ``info.json``, the episode index's continuity and
  uniqueness, a corrupt image or parquet file) and every episode against the others and against
  the store (the same arrays, each of one dtype and per-step shape);
- the episodes are written as one store transaction (``EpisodeStore.extend``): a kill, a full disk
  or any error before its commit leaves the store as it was;
- an episode whose content hash the store already holds is skipped, so re-running an import after
  a crash, or twice, never doubles an episode.

What a LeRobot dataset says of its robot (fps, robot_type, state and action names, cameras) is
kept in the store's manifest (``embodiment``; collect writes the same from the embodiment's spec),
a dataset whose fps or names disagree with the store's is refused, and an export writes them
back. ``split`` and ``task`` only fill in episodes that carry none: a dataset ravla exported keeps
its splits and task ids on the way back.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ravla.data.episode import Episode, episode_hash
from ravla.data.hub import is_hub_id, snapshot
from ravla.data.lerobot import VideoOptions, embodiment_of, read_info, read_lerobot, write_lerobot
from ravla.data.libero_hdf5 import read_hdf5
from ravla.errors import RavlaError
from ravla.store.location import Local, Remote, is_url, local_path
from ravla.store.zarr_store import ZarrStore

FORMATS = ("lerobot", "libero-hdf5")
log = logging.getLogger(__name__)


@dataclass
class Imported:
    imported: int  # episodes added
    skipped: int  # episodes the store already held (same content hash)
    unknown_success: int = 0  # of those added, how many record no success (a LeRobot dataset's)


def _store(target: str | Path, *, create: bool) -> ZarrStore:
    """The store at a directory or a store URL (``s3://bucket/prefix/name``, as ``store.root`` takes;
    storage options from the environment: AWS_ENDPOINT_URL, AWS_PROFILE, …)."""
    if is_url(str(target)) and not str(target).startswith("file://"):
        url = str(target).rstrip("/").removesuffix("/episodes.zarr")
        return ZarrStore(ZarrStore.Options(root=url.rsplit("/", 1)[0]), path=url, create=create)
    path = local_path(target)
    if path.exists() and not path.is_dir():
        raise RavlaError("a store is a directory; this is a file", where=str(path))
    if path.name == "episodes.zarr":
        path = path.parent
    return ZarrStore(ZarrStore.Options(root=str(path.parent)), path=path, create=create)


def _local(target: str | Path, what: str) -> Path:
    """A dataset to import from or export to: a local path (``file://`` too); a URL is refused."""
    if is_url(str(target)) and not str(target).startswith("file://"):
        raise RavlaError(
            f"{what} must be a local directory (or file:// URL), not an object-store URL", where=str(target)
        )
    return local_path(target)


def _signature(ep: Episode) -> dict[str, tuple[str, tuple[int, ...]]]:
    return {k: (str(v.dtype), tuple(v.shape[1:])) for k, v in ep.data.items()}


def _store_signature(st: ZarrStore) -> dict[str, tuple[str, tuple[int, ...]]] | None:
    if not len(st.episodes):
        return None
    first = {k: st.episodes.read(k, np.zeros(1, np.int64)) for k in st.episodes.keys()}
    return {k: (str(v.dtype), tuple(v.shape[1:])) for k, v in first.items()}


def _describe(sig: dict[str, tuple[str, tuple[int, ...]]]) -> str:
    return ", ".join(f"{k} {d} {s}" for k, (d, s) in sorted(sig.items()))


def import_episodes(
    source: str | Path,
    store: str | Path,
    *,
    format: str,
    task: str | None = None,
    split: str = "train",
    wait: bool = False,
) -> Imported:
    if format not in FORMATS:
        raise RavlaError(f"unknown format '{format}'; formats: {', '.join(FORMATS)}", where="--format")
    named = str(source)
    source = _local(source, "the dataset to import")
    st = _store(store, create=True)  # a store location that cannot be is refused before the dataset is read
    existed = st.loc.exists()
    if not source.exists():
        if format == "lerobot" and is_hub_id(named):  # a Hub dataset id, as LeRobot names datasets
            source = snapshot(named, "dataset", what="a LeRobot dataset")
        else:
            also = " (nor a Hugging Face Hub dataset id, owner/name)" if format == "lerobot" else ""
            raise RavlaError(f"no such file or directory{also}", where=str(source))

    record = None
    if format == "lerobot":
        record = embodiment_of(read_info(source))

    def episodes() -> Iterator[Episode]:
        if format == "lerobot":
            yield from read_lerobot(source, split=split, task=task)
        else:
            files = sorted(source.glob("*.hdf5")) if source.is_dir() else [source]
            if not files:
                raise RavlaError("no .hdf5 files", where=str(source))
            for f in files:
                for ep in read_hdf5(f, task=task):
                    ep.meta.split = split
                    yield ep

    try:
        return _import(st, source, episodes, store, wait, record)
    except BaseException:
        if not existed:  # leave no empty store behind (only the lock file or lease was made)
            _remove_if_empty(st.loc)
        raise


def _remove_if_empty(loc: Local | Remote) -> None:
    if isinstance(loc, Remote):
        objects = loc.fs.find(loc.path)
        if all(o.rsplit("/", 1)[-1] == ".writer.lease" for o in objects):
            loc.rmtree()
        return
    path = loc.path
    if path.is_dir() and all(p.name == ".writer.lock" for p in path.iterdir()):
        for p in path.iterdir():
            p.unlink()
        path.rmdir()


def _check_embodiment(st: ZarrStore, record: dict[str, Any] | None, source: Path) -> dict[str, Any] | None:
    """The store's embodiment record after this import; a dataset of another fps or names is refused."""
    stored = st.manifest().get("embodiment") if len(st.episodes) else None
    if record is None:
        return None
    if stored is None:
        return record
    for key in ("fps", "state_names", "action_names"):
        a, b = stored.get(key), record.get(key)
        if a is not None and b is not None and (float(a) != float(b) if key == "fps" else a != b):
            raise RavlaError(
                f"the dataset's {key} is {b}, the store's episodes have {a}; import it into another store",
                where=str(source / "meta/info.json"),
            )
    return {k: stored.get(k) if stored.get(k) is not None else record.get(k) for k in record}


def _import(
    st: ZarrStore, source: Path, episodes: Any, store: str | Path, wait: bool, record: dict[str, Any] | None
) -> Imported:
    with st.writer(wait=wait):
        have = st.episodes.hashes()  # the store's index checks out, or this is a RavlaError
        record = _check_embodiment(st, record, source)
        want = _store_signature(st)
        # validate everything first: a bad episode anywhere adds nothing
        n_new, n_skip, n_unknown, seen = 0, 0, 0, set(have)
        for i, ep in enumerate(episodes()):
            sig = _signature(ep)
            if want is None:
                want, first = sig, i
            elif sig != want:
                ref = "the store's" if len(st.episodes) else f"episode {first}'s"
                raise RavlaError(
                    f"episode {i} has arrays {_describe(sig)}; {ref} are {_describe(want)}", where=str(source)
                )
            h = episode_hash(ep.data)
            if h in seen:
                n_skip += 1
            else:
                seen.add(h)
                n_new += 1
                n_unknown += ep.meta.success is None
        if n_new:

            def fresh() -> Iterator[Episode]:
                taken = set(have)
                for ep in episodes():
                    h = episode_hash(ep.data)
                    if h not in taken:
                        taken.add(h)
                        yield ep
                if len(taken) - len(have) != n_new:  # raised inside the transaction: nothing commits
                    raise RavlaError(
                        f"the dataset changed while it was imported ({len(taken) - len(have)} new "
                        f"episodes, {n_new} validated)",
                        where=str(source),
                    )

            st.episodes.extend(fresh())
        if record is not None and (n_new or len(st.episodes)) and st.manifest().get("embodiment") != record:
            st.update_manifest(embodiment=record)  # also on a re-run that found a crash left it out
    if n_skip:
        log.info("%d episode(s) of %s already in %s: skipped", n_skip, source, store)
    return Imported(imported=n_new, skipped=n_skip, unknown_success=n_unknown)


class _Episodes(Sequence[Episode]):
    """A store's episodes read one at a time as the export reaches them, not all held at once."""

    def __init__(self, st: ZarrStore, idx: list[int]):
        self.st, self.idx = st, idx

    def __len__(self) -> int:
        return len(self.idx)

    # ignore[override]: Sequence's is also typed for a slice; the exporters index one episode at a time
    def __getitem__(self, i: int) -> Episode:  # type: ignore[override]
        return self.st.episodes.get(self.idx[i])


def export_episodes(
    store: str | Path,
    dest: str | Path,
    *,
    format: str = "lerobot",
    split: str | None = None,
    fps: float | None = None,
    robot_type: str | None = None,
    video: VideoOptions | None = None,
) -> int:
    """Write a store's episodes (of ``split``, or all) as a LeRobot v3 dataset; fps, robot type and
    feature names come from the store's embodiment record, or ``fps``/``robot_type`` where given."""
    if format != "lerobot":
        raise RavlaError(f"unknown export format '{format}'; formats: lerobot", where="--format")
    dest = _local(dest, "the export destination")
    if dest.exists() and not dest.is_dir():
        raise RavlaError("the export destination is a file; give a new or empty directory", where=str(dest))
    st = _store(store, create=False)
    record = st.manifest().get("embodiment") or {}
    fps = fps or record.get("fps")
    if not fps:
        raise RavlaError(
            "the store records no fps (it was collected before ravla recorded its embodiment); give it with --fps",
            where=str(store),
        )
    idx = st.episodes.select(split=split)
    if not idx:
        raise RavlaError(f"no episodes{f' of split {split!r}' if split else ''} to export", where=str(store))
    made = not dest.exists()
    try:
        return write_lerobot(
            _Episodes(st, idx),
            dest,
            fps=float(fps),
            robot_type=robot_type or record.get("robot_type"),
            state_names=record.get("state_names"),
            action_names=record.get("action_names"),
            video=video,
        )
    except BaseException as exc:
        if made:  # a failed export leaves no half-written dataset behind
            shutil.rmtree(dest, ignore_errors=True)
        if isinstance(exc, OSError):
            raise RavlaError(f"cannot write the dataset ({exc.strerror or exc})", where=str(dest)) from None
        raise
