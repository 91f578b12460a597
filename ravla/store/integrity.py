"""The committed episodes checked against their content hashes, cheaply enough for every compose.

Decoding and hashing every episode (what ``ravla buffer verify`` does) costs one decode per image
chunk — one frame per chunk by default — which ``ravla bench store`` measures at tens of seconds for
a sized store. So compose checks by the stored bytes: once every episode has been decoded and found
to match its hash, the sha256 of each file of ``episodes.zarr`` is recorded, the *seal*
(``.episodes-seal.json`` in the store's directory). The next check hashes the files as they lie (a
read each, no decoding) and decodes only the episodes that own a chunk file that differs from the
seal, is new, or is gone — an append rewrites the chunks its rows share and adds new ones, damage
changes any — and, if they match, records the seal again. A file whose size and modification time
(ns) are those the seal recorded, and which was last written well before the seal, is taken as
sealed without reading it (writing a file changes its mtime; a change made to look untouched is what
``ravla buffer verify`` is for): on a sized store the unchanged check is then a stat per file.

Array metadata (``zarr.json``) is sealed without its ``shape`` (which every append grows): any other
change to it decodes every episode. ``meta/`` (the index and the per-episode metadata) is not
covered by episode hashes; the store checks it itself on every open.

An object store has no local files to hash: there every episode is decoded, every time.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from ravla.errors import RavlaError

log = logging.getLogger(__name__)

SEAL = ".episodes-seal.json"
MTIME_MARGIN_NS = 2_000_000_000
NOTHING_RAN = "nothing ran (`ravla buffer verify` names every damaged episode)"


def check_episodes(store: Any) -> dict[str, Any]:
    """Refuse (RavlaError) a store whose committed episodes no longer match their content hashes; what
    was checked: ``{"episodes": n, "decoded": k, "files": m, "seconds": s}``."""
    t0 = time.perf_counter()
    episodes = store.episodes
    n = len(episodes)
    root = _local_root(episodes)
    if root is None:
        _decode(episodes, range(n))
        return {"episodes": n, "decoded": n, "files": 0, "seconds": round(time.perf_counter() - t0, 3)}
    seal_path = root.parent / SEAL
    seal = _read_seal(seal_path, root)
    stats = _stat_files(root)
    files = _hash_files(root, stats, seal)
    todo = _episodes_to_decode(episodes, root, files, seal, n)
    _decode(episodes, todo)
    if todo or seal is None or seal.get("files") != files or seal.get("count") != n or seal.get("stats") != stats:
        _write_seal(seal_path, root, files, stats, n)
    return {
        "episodes": n,
        "decoded": len(todo),
        "files": len(files),
        "seconds": round(time.perf_counter() - t0, 3),
    }


def _local_root(episodes: Any) -> Path | None:
    path = getattr(episodes, "path", None)
    if path is None or getattr(path, "remote", True):
        return None
    p = Path(os.fspath(path))
    return p if p.is_dir() else None


def _stat_files(root: Path) -> dict[str, list[int]]:
    """[size, mtime_ns] of every file under ``root``, by relative path (os.scandir: a sized store has
    tens of thousands of chunk files, and pathlib per file costs more than the stat)."""
    out: dict[str, list[int]] = {}
    stack = [("", os.fspath(root))]
    while stack:
        rel, path = stack.pop()
        with os.scandir(path) as it:
            for entry in it:
                name = f"{rel}{entry.name}"
                if entry.is_dir(follow_symlinks=False):
                    stack.append((f"{name}/", entry.path))
                else:
                    st = entry.stat(follow_symlinks=False)
                    out[name] = [st.st_size, st.st_mtime_ns]
    return out


def _hash_files(root: Path, stats: dict[str, list[int]], seal: dict[str, Any] | None) -> dict[str, str]:
    """sha256 of every file under ``root`` (``zarr.json``: without its ``shape``); a file the seal
    recorded with the same size and mtime keeps its sealed hash unread."""
    sealed, sealed_stats = (seal or {}).get("files", {}), (seal or {}).get("stats", {})
    # mtimes tick coarsely (a few ms): a file written close to when the seal was is read again
    trusted_before = int((seal or {}).get("written_ns", 0)) - MTIME_MARGIN_NS
    out = {}
    for rel, st in stats.items():
        if rel in sealed and sealed_stats.get(rel) == st and st[1] < trusted_before:
            out[rel] = sealed[rel]
            continue
        data = (root / rel).read_bytes()
        if rel.endswith("zarr.json"):
            try:
                meta = json.loads(data)
            except (json.JSONDecodeError, UnicodeDecodeError):
                meta = None  # hashed as it lies: any change shows, and the store names it on open
            if isinstance(meta, dict):
                meta.pop("shape", None)
                data = json.dumps(meta, sort_keys=True).encode()
        out[rel] = hashlib.sha256(data).hexdigest()
    return out


def _read_seal(path: Path, root: Path) -> dict[str, Any] | None:
    try:
        seal = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None  # none yet, or torn: decode everything once
    if not isinstance(seal, dict) or seal.get("root") != root.name or not isinstance(seal.get("files"), dict):
        return None
    if not isinstance(seal.get("stats"), dict):
        seal["stats"] = {}
    return seal


def _write_seal(path: Path, root: Path, files: dict[str, str], stats: dict[str, list[int]], count: int) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        seal = {"root": root.name, "count": count, "written_ns": time.time_ns(), "files": files, "stats": stats}
        tmp.write_text(json.dumps(seal))
        tmp.replace(path)
    except OSError as exc:  # a read-only store: the next check decodes again
        log.info("episode seal not written (%s)", exc.strerror or exc)
        tmp.unlink(missing_ok=True)


def _episodes_to_decode(
    episodes: Any, root: Path, files: dict[str, str], seal: dict[str, Any] | None, n: int
) -> list[int]:
    if seal is None:
        return list(range(n))
    sealed: dict[str, str] = seal["files"]
    changed = {k for k in files.keys() | sealed.keys() if files.get(k) != sealed.get(k)}
    todo: set[int] = set(range(min(int(seal.get("count", 0)), n), n))  # committed since
    if not changed:
        return sorted(todo)
    ends = np.asarray(episodes.episode_ends, dtype=np.int64)
    rows_of: dict[str, int] = {}
    for rel in sorted(changed):
        parts = rel.split("/")
        if parts[0] != "data":
            continue  # meta/: checked by the store itself
        if parts[-1] == "zarr.json" or len(parts) < 4 or parts[2] != "c":
            return list(range(n))  # an array's metadata changed (not only its shape)
        try:
            i = int(parts[3])
            if parts[1] not in rows_of:
                rows_of[parts[1]] = _chunk_rows(root / "data" / parts[1])
            rows = rows_of[parts[1]]
        except (ValueError, RavlaError):
            return list(range(n))
        first = int(np.searchsorted(ends, i * rows, side="right"))
        last = int(np.searchsorted(ends, (i + 1) * rows - 1, side="right"))
        todo.update(range(first, min(last, n - 1) + 1))
    return sorted(e for e in todo if e < n)


def _chunk_rows(array_dir: Path) -> int:
    """Rows (time steps) per chunk of a data array, from its ``zarr.json``."""
    try:
        meta = json.loads((array_dir / "zarr.json").read_text())
        return int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])
    except (OSError, KeyError, TypeError, ValueError, json.JSONDecodeError):
        raise RavlaError("unreadable array metadata", where=str(array_dir / "zarr.json")) from None


def _decode(episodes: Any, idx: Any) -> None:
    where = str(getattr(episodes, "path", "episodes"))
    for i in idx:
        meta = episodes.meta(i)
        damaged = f"episode {i} ({meta.task})"
        try:
            same = episodes.stored_hash(i) == meta.sha256
        except RavlaError as exc:
            raise RavlaError(f"{damaged} is unreadable ({exc}); {NOTHING_RAN}", where=where) from None
        except Exception as exc:  # a damaged chunk that no longer decodes
            raise RavlaError(f"{damaged} is unreadable ({type(exc).__name__}); {NOTHING_RAN}", where=where) from None
        if not same:
            raise RavlaError(
                f"{damaged} no longer matches its content hash: its data changed since it was written; {NOTHING_RAN}",
                where=where,
            )
