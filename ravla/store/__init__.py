"""Stores: the episode store and context buffers behind one small interface (docs/stores.md)."""

from __future__ import annotations

from typing import Any

from ravla.errors import RavlaError
from ravla.store.base import BufferData, EpisodeStore, Store

__all__ = ["BufferData", "EpisodeStore", "Store", "open_store"]


def open_store(target: Any, *, create: bool = True) -> Store:
    """The store of a Spec (built from its ``store`` section), of a store directory, or of a store URL
    (``s3://bucket/prefix/name``)."""
    from ravla.registry import registry
    from ravla.spec import Spec

    if isinstance(target, Store):
        return target
    if isinstance(target, Spec):
        return registry().build("stores", target.store, name=target.name)
    from ravla.store.location import is_url, local_path

    if is_url(target) and not str(target).startswith("file://"):
        from ravla.store.zarr_store import ZarrStore

        # storage options of a bare URL come from the environment (AWS_ENDPOINT_URL, AWS_PROFILE, …)
        return ZarrStore(
            ZarrStore.Options(root=str(target).rstrip("/").rsplit("/", 1)[0]),
            path=str(target).rstrip("/"),
            create=False,
        )
    path = local_path(target)  # file:// URLs; s3:/x (a URL that lost its //) is refused, not made a directory
    if not path.exists():
        raise RavlaError("store path does not exist", where=str(path))
    if not path.is_dir():
        raise RavlaError("a store is a directory (stores/<name>); this is a file", where=str(path))
    if path.name == "episodes.zarr":
        path = path.parent
    from ravla.store.zarr_store import ZarrStore

    return ZarrStore(ZarrStore.Options(root=str(path.parent)), path=path, create=False)
