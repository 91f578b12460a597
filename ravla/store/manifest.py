"""The store manifest: layout, the ravla version that wrote it, normalisation statistics.

Written atomically (temporary file + rename on a local disk, one PUT on an object store), so a
crash leaves the old or the new manifest, never half of one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ravla.errors import RavlaError
from ravla.store.base import LAYOUT
from ravla.store.location import Local, Remote
from ravla.version import __version__


def _major_minor(v: str) -> tuple[str, ...]:
    return tuple(v.split("+")[0].split(".")[:2])


def new_manifest(backend: str) -> dict[str, Any]:
    return {"layout": LAYOUT, "ravla_version": __version__, "backend": backend}


def check_manifest(m: dict[str, Any], where: str) -> None:
    """Refuse a store of another layout or written by an incompatible ravla version."""
    layout = m.get("layout")
    if layout != LAYOUT:
        raise RavlaError(
            f"store has layout {layout!r}, this ravla ({__version__}) reads {LAYOUT!r}; "
            "re-create it with this version or use the ravla that wrote it",
            where=where,
        )
    written = str(m.get("ravla_version", "?"))
    if _major_minor(written) != _major_minor(__version__) and "unknown" not in written + __version__:
        raise RavlaError(
            f"store was written by ravla {written}, this is ravla {__version__}; "
            "use that version or re-create the store",
            where=where,
        )


def read_json(path: Path | Local | Remote) -> dict[str, Any]:
    path = Local(path) if isinstance(path, Path) else path
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise RavlaError(f"corrupted JSON (not UTF-8 text, byte {exc.start})", where=str(path)) from None
    except json.JSONDecodeError as exc:
        raise RavlaError(f"corrupted JSON ({exc.msg} at line {exc.lineno})", where=str(path)) from None
    except OSError as exc:
        raise RavlaError(f"cannot read ({exc.strerror or exc})", where=str(path)) from None
    if not isinstance(data, dict):
        raise RavlaError(f"corrupted JSON (a {type(data).__name__}, not an object)", where=str(path))
    return data


def write_json(path: Path | Local | Remote, data: dict[str, Any]) -> None:
    path = Local(path) if isinstance(path, Path) else path
    try:
        path.write_bytes(json.dumps(data, indent=2, sort_keys=True, default=str).encode())
    except OSError as exc:
        raise RavlaError(
            f"cannot write ({exc.strerror or exc}; is the store read-only or the disk full?)", where=str(path)
        ) from None
