"""Where a store lives: a local directory, or a prefix on an object store reached through fsspec.

``root: stores`` (or ``file:///abs/path``) is a local directory, written as before: zarr's
``LocalStore``, files replaced by temporary file + rename, ``flock`` for the writer. Any other
fsspec URL (``s3://bucket/prefix``, ``gs://…``, ``memory://…``) is a :class:`Remote` location: zarr
reads and writes it through ``FsspecStore``, each object is put whole (an S3 PUT is atomic), and the
writer holds a lease object instead of a lock (``ravla.store.lock.LeaseLock``).

Both kinds offer the handful of operations the zarr backend needs, so it is written once.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlsplit

from ravla.errors import RavlaError

# protocol -> the package that implements it, for the "missing extra" message
_EXTRAS = {
    "s3": ("s3fs", "ravla[s3]"),
    "s3a": ("s3fs", "ravla[s3]"),
    "gs": ("gcsfs", "gcsfs"),
    "gcs": ("gcsfs", "gcsfs"),
    "az": ("adlfs", "adlfs"),
    "abfs": ("adlfs", "adlfs"),
}
_BUCKETED = {"s3", "s3a", "gs", "gcs", "az", "abfs"}  # the URL's first component is a bucket


_SCHEME = re.compile(r"[A-Za-z][A-Za-z0-9+.-]+:")  # a path's first part that is a URL scheme (not a drive: C:)


def is_url(target: Any) -> bool:
    return isinstance(target, str) and "://" in target


def join(root: str, name: str) -> str:
    """``root`` (a directory or a URL) joined with ``name``."""
    return f"{root.rstrip('/')}/{name}" if is_url(root) else str(Path(root) / name)


def location(target: str | Path, storage_options: dict[str, Any] | None = None) -> Local | Remote:
    """The location of ``target``: a local path (``file://`` URLs included) or an fsspec URL."""
    if isinstance(target, Path) or not is_url(target) or target.startswith("file://"):
        return Local(local_path(target))
    return Remote.open(target, dict(storage_options or {}))


def local_path(target: str | Path) -> Path:
    """``target`` as a local path (a ``file://`` URL's path). A path that starts like a URL whose
    ``//`` was lost (``s3:/bucket/x``: what ``pathlib.Path("s3://bucket/x")`` makes of a URL) is
    refused: taken as a path it would create a local directory named ``s3:``."""
    text = str(target)
    if text.startswith("file://"):
        return Path(urlsplit(text).path)
    if is_url(text):
        raise RavlaError("a URL where a local directory is needed", where=text)
    first = text.split("/", 1)[0]  # as written: ./s3:/x is a local directory named s3:
    if _SCHEME.fullmatch(first):
        raise RavlaError(
            f"looks like a URL with its '//' lost ({first}/…); write {first}//… for an object store, "
            f"or ./{text} for a local directory of that name",
            where=text,
        )
    return Path(text)


class Local:
    remote: Literal[False] = False  # a Literal, so ``if loc.remote`` tells mypy which of the two it is

    def __init__(self, path: Path):
        self.path = Path(path)

    def __truediv__(self, name: str) -> Local:
        return Local(self.path / name)

    def __str__(self) -> str:
        return str(self.path)

    def __fspath__(self) -> str:
        return str(self.path)

    @property
    def name(self) -> str:
        return self.path.name

    def is_file(self) -> bool:
        return self.path.is_file()

    def is_dir(self) -> bool:
        return self.path.is_dir()

    def exists(self) -> bool:
        return self.path.exists()

    def read_bytes(self) -> bytes:
        return self.path.read_bytes()

    def write_bytes(self, data: bytes) -> None:
        """Replace the file atomically (temporary file + rename)."""
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(data)
            os.replace(tmp, self.path)
        finally:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass

    def dirs(self, suffix: str) -> list[str]:
        """Names of the sub-directories ending in ``suffix`` (hidden ones left out)."""
        if not self.path.is_dir():
            return []
        return sorted(p.name for p in self.path.glob(f"*{suffix}") if p.is_dir() and not p.name.startswith("."))

    def zarr(self) -> Any:
        return self.path


class Remote:
    """A prefix on an fsspec filesystem (``fs``) at ``path`` (no protocol), named by ``url``."""

    remote: Literal[True] = True

    def __init__(self, fs: Any, path: str, url: str, storage_options: dict[str, Any]):
        self.fs, self.path, self.url, self.storage_options = fs, path.rstrip("/"), url.rstrip("/"), storage_options

    @classmethod
    def open(cls, url: str, storage_options: dict[str, Any]) -> Remote:
        import fsspec

        protocol = url.split("://", 1)[0]
        try:
            fs, path = fsspec.core.url_to_fs(url, **storage_options)
        except ImportError:
            package, extra = _EXTRAS.get(protocol, (protocol, protocol))
            raise RavlaError(f"a {protocol}:// store needs {package}: pip install '{extra}'", where=url) from None
        except ValueError as exc:  # fsspec: "Protocol not known"
            raise RavlaError(
                f"not a store URL ({exc}); use a directory or an fsspec URL such as s3://bucket/prefix", where=url
            ) from None
        except TypeError as exc:
            raise RavlaError(f"bad storage_options for {protocol}:// ({exc})", where="store.storage_options") from None
        loc = cls(fs, path, url, storage_options)
        if protocol in _BUCKETED:
            loc._check_bucket()
        return loc

    def _check_bucket(self) -> None:
        bucket = self.path.split("/", 1)[0]
        try:
            self.fs.ls(bucket, refresh=True)
        except FileNotFoundError:
            raise RavlaError(f"bucket '{bucket}' does not exist; create it first", where=self.url) from None
        except PermissionError as exc:
            raise RavlaError(f"no access to bucket '{bucket}' ({exc})", where=self.url) from None
        except Exception as exc:  # unreachable endpoint, no credentials: botocore's many types
            raise RavlaError(f"cannot reach the object store ({type(exc).__name__}: {exc})", where=self.url) from None

    def __truediv__(self, name: str) -> Remote:
        return Remote(self.fs, f"{self.path}/{name}", f"{self.url}/{name}", self.storage_options)

    def __str__(self) -> str:
        return self.url

    def __reduce__(self) -> tuple[Any, ...]:
        return Remote.open, (self.url, self.storage_options)

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[-1]

    def is_file(self) -> bool:
        try:
            return self.fs.info(self.path).get("type") == "file"
        except FileNotFoundError:
            return False

    def is_dir(self) -> bool:
        """A prefix "exists" on an object store when some object lies under it."""
        try:
            return bool(self.fs.ls(self.path, detail=False, refresh=True))
        except FileNotFoundError:
            return False

    def exists(self) -> bool:
        return self.is_file() or self.is_dir()

    def read_bytes(self) -> bytes:
        return self.fs.cat_file(self.path)

    def write_bytes(self, data: bytes) -> None:
        """One PUT: readers see the old object or the new one."""
        self.fs.pipe_file(self.path, data)
        self.fs.invalidate_cache(self.path)

    def dirs(self, suffix: str) -> list[str]:
        try:
            entries = self.fs.ls(self.path, detail=True, refresh=True)
        except FileNotFoundError:
            return []
        names = (e["name"].rstrip("/").rsplit("/", 1)[-1] for e in entries if e.get("type") == "directory")
        return sorted(n for n in names if n.endswith(suffix) and not n.startswith("."))

    def rmtree(self) -> None:
        try:
            self.fs.rm(self.path, recursive=True)
        except FileNotFoundError:
            pass
        self.fs.invalidate_cache(self.path)

    def zarr(self) -> Any:
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(self.url, storage_options=self.storage_options, read_only=False)
