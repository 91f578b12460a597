"""The store's exclusive writer lock.

zarr itself does not coordinate writers: two processes appending to one store silently lose data
(DESIGN.md §11). ``flock`` on ``<store>/.writer.lock`` makes one process the writer; the kernel
drops the lock when that process dies, even by SIGKILL, so a crashed writer never wedges the
store. Re-entrant within a process, so a stage holding the lock can call code that takes it too.
"""

from __future__ import annotations

import fcntl
import os
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from ravla.errors import RavlaError


class WriterLock:
    def __init__(self, path: Path):
        self.path = path
        self._fd: int | None = None
        self._depth = 0
        self._owner: int | None = None  # thread id holding it
        self._mutex = threading.Lock()

    @contextmanager
    def hold(self, *, wait: bool = False, timeout: float | None = None) -> Iterator[None]:
        me = threading.get_ident()
        with self._mutex:
            reentrant = self._fd is not None and self._owner == me
            if reentrant:
                self._depth += 1
        if not reentrant:
            self._acquire(wait=wait, timeout=timeout)
        try:
            yield
        finally:
            with self._mutex:
                self._depth -= 1
                if self._depth == 0 and self._fd is not None:
                    fcntl.flock(self._fd, fcntl.LOCK_UN)
                    os.close(self._fd)
                    self._fd, self._owner = None, None

    def _acquire(self, *, wait: bool, timeout: float | None) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise RavlaError(f"cannot take the writer lock ({exc.strerror or exc}); a store that is written to "
                             "must be a writable directory", where=str(self.path.parent)) from None
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not wait or (deadline is not None and time.monotonic() >= deadline):
                    holder = _read_holder(fd)
                    os.close(fd)
                    raise RavlaError(
                        f"another process{holder} is writing to this store; one writer at a time "
                        "(wait for it, or pass wait=True / --wait)",
                        where=str(self.path.parent),
                    ) from None
                time.sleep(0.05)
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        with self._mutex:
            self._fd, self._owner, self._depth = fd, threading.get_ident(), 1


def _read_holder(fd: int) -> str:
    try:
        pid = os.pread(fd, 32, 0).decode().strip()
    except OSError:
        return ""
    return f" (pid {pid})" if pid.isdigit() else ""
