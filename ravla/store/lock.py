"""The store's one writer: an exclusive ``flock`` on a local store, a lease object on an object store.

zarr itself does not coordinate writers: two processes appending to one store silently lose data
(measured: two writers of 50 episodes each damaged 27 of 100, both exiting 0). Both locks here
make one process the writer and are re-entrant within it, so a stage holding the lock can call code that takes it too.

- :class:`WriterLock` (local directory): ``flock`` on ``<store>/.writer.lock``; the kernel drops it
  when its holder dies, even by SIGKILL, so a crashed writer never wedges the store.
- :class:`LeaseLock` (object store, which has no ``flock``): ``<store>/.writer.lease``, an object
  created with a conditional put (S3 ``If-None-Match: *``), so of two writers exactly one creates
  it. The holder renews it in the background; a lease not renewed for ``seconds`` (its holder
  crashed) is taken over with a compare-and-swap put (``If-Match`` its ETag), so of two takers one
  wins. Before every commit the writer checks that the lease is still its own.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ravla.errors import RavlaError

log = logging.getLogger(__name__)


class _Reentrant:
    """``hold()``: take the lock (or join this thread's hold of it) for the ``with`` block."""

    def __init__(self) -> None:
        self._depth = 0
        self._owner: int | None = None  # thread id holding it
        self._mutex = threading.Lock()

    @contextmanager
    def hold(self, *, wait: bool = False, timeout: float | None = None) -> Iterator[None]:
        me = threading.get_ident()
        with self._mutex:
            reentrant = self._depth > 0 and self._owner == me
            if reentrant:
                self._depth += 1
        if not reentrant:
            self._acquire(wait=wait, timeout=timeout)
            with self._mutex:
                self._owner, self._depth = me, 1
        try:
            yield
        finally:
            with self._mutex:
                self._depth -= 1
                last = self._depth == 0
                if last:
                    self._owner = None
            if last:
                self._release()

    def held(self) -> bool:
        """Whether the calling thread holds the lock."""
        with self._mutex:
            return self._depth > 0 and self._owner == threading.get_ident()

    def check(self) -> None:
        """Raise a RavlaError if this process no longer holds the lock (a lease taken over)."""

    def _acquire(self, *, wait: bool, timeout: float | None) -> None:
        raise NotImplementedError

    def _release(self) -> None:
        raise NotImplementedError


def _busy(holder: str, where: str, extra: str = "") -> RavlaError:
    return RavlaError(
        f"another process{holder} is writing to this store; one writer at a time "
        f"(wait for it, or pass wait=True / --wait){extra}",
        where=where,
    )


class WriterLock(_Reentrant):
    def __init__(self, path: Path):
        super().__init__()
        self.path = path
        self._fd: int | None = None

    def _acquire(self, *, wait: bool, timeout: float | None) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise RavlaError(
                f"cannot take the writer lock ({exc.strerror or exc}); a store that is written to "
                "must be a writable directory",
                where=str(self.path.parent),
            ) from None
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not wait or (deadline is not None and time.monotonic() >= deadline):
                    holder = _read_holder(fd)
                    os.close(fd)
                    raise _busy(holder, str(self.path.parent)) from None
                time.sleep(0.05)
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._fd = fd

    def _release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _read_holder(fd: int) -> str:
    try:
        pid = os.pread(fd, 32, 0).decode().strip()
    except OSError:
        return ""
    return f" (pid {pid})" if pid.isdigit() else ""


class LeaseLock(_Reentrant):
    """The writer lease at ``loc`` (a ``Remote`` location), valid ``seconds`` past its last renewal."""

    def __init__(self, loc: Any, where: str, seconds: float = 60.0):
        super().__init__()
        self.loc, self.where, self.seconds = loc, where, float(seconds)
        self._token: str | None = None
        self._etag: str | None = None
        self._lost: str | None = None
        self._stop = threading.Event()
        self._beat: threading.Thread | None = None
        self._s3 = type(loc.fs).__name__ == "S3FileSystem"  # conditional overwrite and delete (If-Match)

    # -- the object -------------------------------------------------------------------------

    def _body(self, token: str) -> bytes:
        return json.dumps(
            {
                "owner": f"{socket.gethostname()} pid {os.getpid()}",
                "token": token,
                "expires": time.time() + self.seconds,
                "seconds": self.seconds,
            }
        ).encode()

    def _read(self) -> tuple[dict[str, Any], str | None] | None:
        fs = self.loc.fs
        try:
            fs.invalidate_cache(self.loc.path)
            etag = fs.info(self.loc.path).get("ETag")
            body = json.loads(fs.cat_file(self.loc.path))
        except FileNotFoundError:
            return None
        except (ValueError, UnicodeDecodeError):  # a torn or foreign object: treat as expired
            return {"owner": "unknown", "expires": 0}, etag
        return body, etag

    def _create(self, token: str) -> bool:
        try:
            out = self.loc.fs.pipe_file(self.loc.path, self._body(token), mode="create")
        except FileExistsError:
            return False
        self._token, self._etag = token, _etag(out) or self._info_etag()
        return True

    def _replace(self, etag: str | None, token: str) -> bool:
        """Compare-and-swap: overwrite the lease only if it is still the object with ``etag``."""
        fs = self.loc.fs
        if self._s3 and etag:
            try:
                out = fs.pipe_file(self.loc.path, self._body(token), IfMatch=etag)
            except (OSError, FileNotFoundError):  # 412 PreconditionFailed, or gone
                return False
            self._token, self._etag = token, _etag(out) or self._info_etag()
            return True
        # no conditional overwrite on this filesystem: delete, then create exclusively
        try:
            fs.rm_file(self.loc.path)
        except FileNotFoundError:
            pass
        return self._create(token)

    def _info_etag(self) -> str | None:
        self.loc.fs.invalidate_cache(self.loc.path)
        try:
            return self.loc.fs.info(self.loc.path).get("ETag")
        except FileNotFoundError:
            return None

    # -- taking, renewing, giving back -------------------------------------------------------

    def _acquire(self, *, wait: bool, timeout: float | None) -> None:
        token = uuid.uuid4().hex  # ours once the put succeeds (another thread of ours may hold the lease)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                if self._create(token):
                    break
                held = self._read()
                if held is None:
                    continue  # released in between: try again
                body, etag = held
                if float(body.get("expires", 0)) < time.time():
                    log.warning(
                        "%s: taking over the writer lease of %s, not renewed for %.0f s (crashed?)",
                        self.where,
                        body.get("owner"),
                        self.seconds,
                    )
                    if self._replace(etag, token):
                        break
                    continue
            except RavlaError:
                raise
            except OSError as exc:
                raise RavlaError(
                    f"cannot take the writer lease ({type(exc).__name__}: {exc}); a store that is "
                    "written to must be writable",
                    where=self.where,
                ) from None
            if not wait or (deadline is not None and time.monotonic() >= deadline):
                until = datetime.fromtimestamp(float(body.get("expires", 0)), UTC).strftime("%H:%M:%S")
                raise _busy(
                    f" ({body.get('owner', 'unknown')}, lease {self.loc.name})",
                    self.where,
                    f"; its lease runs until {until} UTC unless renewed, and a crashed writer's lease "
                    f"is taken over {self.seconds:.0f} s after its last renewal",
                )
            time.sleep(min(0.2, self.seconds / 10))
        self._lost = None
        self._stop.clear()
        self._beat = threading.Thread(target=self._renew_loop, name="ravla-lease", daemon=True)
        self._beat.start()

    def _renew_loop(self) -> None:
        token = self._token
        assert token is not None, "the renewal thread starts only once the lease is taken"
        while not self._stop.wait(self.seconds / 3):
            try:
                held = self._read()
                if held is None or held[0].get("token") != self._token:
                    self._lost = f"held by {held[0].get('owner') if held else 'nobody'} now"
                    log.error("%s: lost the writer lease (%s)", self.where, self._lost)
                    return
                if self._s3:
                    renewed = self._replace(self._etag, token)
                else:  # no compare-and-swap here: overwrite (the token was ours a moment ago)
                    self.loc.fs.pipe_file(self.loc.path, self._body(token))
                    renewed = True
                if not renewed:
                    self._lost = "taken over while renewing"
                    log.error("%s: lost the writer lease (%s)", self.where, self._lost)
                    return
            except Exception as exc:  # a network hiccup: try again at the next beat, while time is left
                log.warning("%s: renewing the writer lease failed (%s: %s)", self.where, type(exc).__name__, exc)

    def check(self) -> None:
        if self._lost is None:
            held = self._read()
            if held is None or held[0].get("token") != self._token:
                self._lost = f"held by {held[0].get('owner') if held else 'nobody'} now"
        if self._lost is not None:
            raise RavlaError(
                f"this process lost the writer lease ({self._lost}: it was not renewed within "
                f"{self.seconds:.0f} s and another writer took it over); nothing more was committed",
                where=self.where,
            )

    def _release(self) -> None:
        self._stop.set()
        if self._beat is not None:
            self._beat.join(timeout=self.seconds)
            self._beat = None
        try:
            held = self._read()
            if held is not None and held[0].get("token") == self._token:
                if self._s3 and held[1]:
                    _s3_delete_if_match(self.loc, held[1])
                else:
                    self.loc.fs.rm_file(self.loc.path)
        except Exception as exc:  # it runs out by itself
            log.warning(
                "%s: could not delete the writer lease (%s); it expires in %.0f s", self.where, exc, self.seconds
            )
        self._token = self._etag = None


def _etag(put_response: Any) -> str | None:
    return put_response.get("ETag") if isinstance(put_response, dict) else None


def _s3_delete_if_match(loc: Any, etag: str) -> None:
    """Delete the lease only if it is still ours (S3 DeleteObject with If-Match)."""
    bucket, key, _ = loc.fs.split_path(loc.path)
    try:
        loc.fs.call_s3("delete_object", Bucket=bucket, Key=key, IfMatch=etag)
    except (OSError, FileNotFoundError):
        pass  # taken over meanwhile: not ours to delete
    loc.fs.invalidate_cache(loc.path)
