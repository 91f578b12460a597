"""ur_rtde in a process of its own, so that every connection attempt and every call can be abandoned.

ur_rtde's constructors hold the GIL while they wait for the controller (measured with ur_rtde
1.6.5: a controller that answers the pre-flight probe and then goes silent stops every thread of
the calling process, so no timeout in it can fire). ``RtdeSession`` runs RTDEReceiveInterface and
RTDEControlInterface in a child process (``session_child.py``) and talks to it over a socket
pair: ``start(timeout)`` waits for both handshakes at most ``timeout`` seconds and then kills the
child, with an error naming the host, the port and the interface that went silent; ``call``
waits at most its own timeout for each answer. A child that dies (the controller's link broke
ur_rtde, or it was killed) is a ``LinkLost`` for every call after it.

``Remote(session, "control").servoL(...)`` reads like the ur_rtde object it stands for.
"""

from __future__ import annotations

import importlib.util
import itertools
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from ravla.errors import RavlaError
from ravla_ur5e.rtde.deadline import ControllerTimeout

log = logging.getLogger(__name__)

CHILD = Path(__file__).with_name("session_child.py")
RTDE_PORT, SCRIPT_PORT = 30004, 30003

# what each stage of the child talks to, for the error that names it
STAGES = {
    "start": "the ur_rtde session process did not start",
    "receive": "ur_rtde's RTDEReceiveInterface did not finish its handshake with {host}:30004 (RTDE)",
    "control": "ur_rtde's RTDEControlInterface did not finish its handshake with {host}:30004 (RTDE) and "
    "the control script upload on {host}:30003",
}


class LinkLost(RavlaError):
    """The link to the controller is gone: the session process ended, or ur_rtde lost the connection."""

    cause = "lost link"


class RtdeSession:
    def __init__(self, host: str, rtde_hz: float, variables: list[str]):
        self.host, self.rtde_hz, self.variables = host, rtde_hz, list(variables)
        self.proc: subprocess.Popen | None = None
        self.conn: Connection | None = None
        self.lost: str | None = None  # why the session ended, once it has
        self._closing = False
        self._ids = itertools.count(1)
        self._pending: dict[int, tuple[threading.Event, dict[str, Any]]] = {}
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._reader: threading.Thread | None = None

    # -- start ----------------------------------------------------------------------------------
    def start(self, timeout: float, budget: float | None = None) -> RtdeSession:
        """Both ur_rtde interfaces connected within ``timeout`` s, or a RavlaError and no child left.
        ``budget`` is the connect_timeout the error names (``timeout`` may be what is left of it)."""
        if importlib.util.find_spec("rtde_control") is None:
            raise RavlaError(
                "the rtde backend needs ur_rtde: pip install 'ur-rtde==1.6.5' "
                "(or pip install -e 'plugins/ravla-ur5e[rtde]')",
                where="embodiment.backend",
            )
        end = time.monotonic() + timeout
        ours, theirs = socket.socketpair()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, str(CHILD), str(theirs.fileno()), str(os.getpid())],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
            )
        finally:
            theirs.close()
        self.conn = Connection(ours.detach())
        self.conn.send(("open", {"host": self.host, "hz": float(self.rtde_hz), "variables": self.variables}))
        stage = "start"
        while True:
            left = end - time.monotonic()
            try:
                if left <= 0 or not self.conn.poll(left):
                    self._kill()
                    raise RavlaError(
                        f"{STAGES[stage].format(host=self.host)} within the connect_timeout of "
                        f"{budget or timeout:g} s: the controller accepted the connection and stopped answering; "
                        "the attempt was abandoned (is it a UR controller, in remote control, "
                        "and not already driven by another client?)"
                    )
                msg = self.conn.recv()
            except (EOFError, OSError):
                code = self._kill()
                raise RavlaError(
                    f"the ur_rtde session for {self.host} ended during {stage} "
                    f"(exit status {code}); ur_rtde could not connect"
                ) from None
            if msg[0] == "stage":
                stage = msg[1]
            elif msg[0] == "error":
                self._kill()
                raise RavlaError(f"ur_rtde could not connect to {self.host} ({msg[1]}): {msg[2]}")
            elif msg[0] == "ready":
                break
        self._reader = threading.Thread(target=self._read, daemon=True, name=f"ur-session-{self.host}")
        self._reader.start()
        return self

    # -- calls ----------------------------------------------------------------------------------
    def call(self, target: str, method: str, args: tuple = (), *, timeout: float, what: str | None = None) -> Any:
        """``target.method(*args)`` in the child; its value, or an error within ``timeout`` s."""
        what = what or f"{method} on {self.host}"
        if self.lost:
            raise LinkLost(f"{what}: {self.lost}")
        rid = next(self._ids)
        done, box = threading.Event(), {}
        with self._lock:
            self._pending[rid] = (done, box)
        try:
            with self._send_lock:
                self.conn.send((rid, target, method, tuple(_plain(a) for a in args)))
        except OSError as exc:
            with self._lock:
                self._pending.pop(rid, None)
            raise LinkLost(f"{what}: the ur_rtde session is gone ({exc})") from None
        if not done.wait(timeout):
            with self._lock:
                self._pending.pop(rid, None)
            raise ControllerTimeout(
                f"{what} did not return within {timeout:g} s; is the controller reachable and running?"
            )
        if "lost" in box:
            raise LinkLost(f"{what}: {box['lost']}")
        if box["ok"]:
            return box["value"]
        raise RavlaError(f"{what} failed in ur_rtde: {box['value']}")

    def _read(self) -> None:
        while True:
            try:
                rid, ok, value = self.conn.recv()
            except (EOFError, OSError, TypeError, ValueError):
                break
            with self._lock:
                slot = self._pending.pop(rid, None)
            if slot is not None:
                slot[1].update(ok=ok, value=value)
                slot[0].set()
        code = None
        if self.proc is not None:
            try:
                code = self.proc.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                pass
        self.lost = (
            "the session was closed"
            if self._closing
            else f"the ur_rtde session process ended (exit status {code}); the link to the controller is lost"
        )
        if not self._closing:
            log.error("ur_rtde session for %s: %s", self.host, self.lost)
        with self._lock:
            pending, self._pending = self._pending, {}
        for done, box in pending.values():
            box["lost"] = self.lost
            done.set()

    # -- end ------------------------------------------------------------------------------------
    def close(self) -> None:
        """Ask the child to exit, and kill it if it has not within a second."""
        self._closing = True
        if self.conn is not None:
            try:
                with self._send_lock:
                    self.conn.send(("exit",))
            except OSError:
                pass
        if self.proc is not None:
            try:
                self.proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                self._kill()
        if self.conn is not None:
            self.conn.close()

    def _kill(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.kill()  # immediate, even for a child stuck in a constructor holding its GIL
        try:
            return self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            return None


def _plain(value: Any) -> Any:
    """Python floats, ints, bools and lists for the child: a numpy scalar would make it import numpy
    to unpickle the first one (measured: the first servoL of an episode then took 60-170 ms)."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    return value


class RemoteMethod:
    def __init__(self, session: RtdeSession, target: str, name: str, timeout: float):
        self.session, self.target, self.name, self.timeout = session, target, name, timeout

    def __call__(self, *args: Any) -> Any:
        return self.call(args, timeout=self.timeout)

    def call(self, args: tuple, *, timeout: float, what: str | None = None) -> Any:
        return self.session.call(self.target, self.name, args, timeout=timeout, what=what)


class Remote:
    """The ur_rtde object ``target`` ("receive" or "control") of a session; each call bounded by ``timeout``."""

    def __init__(self, session: RtdeSession, target: str, timeout: float):
        self._session, self._target, self._timeout = session, target, timeout

    def __getattr__(self, name: str) -> RemoteMethod:
        if name.startswith("_"):
            raise AttributeError(name)
        return RemoteMethod(self._session, self._target, name, self._timeout)
