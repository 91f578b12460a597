"""A pre-flight check of a UR controller, in Python, within one deadline.

Before ur_rtde is started (``session.py``), this probe walks the handshake it will make -- the
dashboard's greeting and PolyScope version, then RTDE protocol version, controller version, an
output recipe, start, one data package, pause -- and turns a silent or wrong peer into a
RavlaError naming the port and the step. All of it shares one deadline (``timeout`` seconds, the
rest of the arm's ``connect_timeout``): every socket wait is given what is left of it, so a peer
that trickles bytes cannot stretch the probe either.
"""

from __future__ import annotations

import socket
import struct
import time

from ravla.errors import RavlaError
from ravla_ur5e.rtde import wire

DASHBOARD_PORT, RTDE_PORT = 29999, 30004


class _Clock:
    def __init__(self, timeout: float, budget: float | None):
        self.timeout, self.end = budget or timeout, time.monotonic() + timeout  # budget: what messages name

    def left(self) -> float:
        """Seconds left; a spent deadline is a TimeoutError here, before the next wait."""
        left = self.end - time.monotonic()
        if left <= 0:
            raise TimeoutError
        return left

    def arm(self, s: socket.socket) -> socket.socket:
        s.settimeout(self.left())
        return s


def _connect(host: str, port: int, name: str, clock: _Clock) -> socket.socket:
    try:
        return socket.create_connection((host, port), timeout=clock.left())
    except TimeoutError:
        raise RavlaError(
            f"UR controller {host}:{port} ({name}) did not accept a connection within the "
            f"connect_timeout of {clock.timeout:g} s"
        ) from None
    except OSError as exc:
        raise RavlaError(f"cannot reach UR controller {host}:{port} ({name}): {exc.strerror or exc}") from None


def _silent(host: str, port: int, name: str, step: str, clock: _Clock) -> RavlaError:
    return RavlaError(
        f"UR controller {host}:{port} ({name}) accepted the connection but did not answer "
        f"{step} within the connect_timeout of {clock.timeout:g} s; check that it is a UR "
        f"controller and that {name} is enabled"
    )


def probe(host: str, *, timeout: float = 3.0, budget: float | None = None) -> dict[str, object]:
    """Check the dashboard and RTDE of ``host`` within ``timeout`` s; returns
    {"polyscope": str, "controller": (4,) tuple}.
    ``budget`` is the connect_timeout the errors name (``timeout`` is what is left of it)."""
    clock = _Clock(timeout, budget)
    info: dict[str, object] = {}
    with _connect(host, DASHBOARD_PORT, "dashboard", clock) as s:
        f = s.makefile("rb")
        try:
            clock.arm(s)
            f.readline()
            info["greeting"] = "ok"
            s.sendall(b"PolyscopeVersion\n")
            clock.arm(s)
            info["polyscope"] = f.readline().decode(errors="replace").strip()
        except TimeoutError:
            raise _silent(host, DASHBOARD_PORT, "dashboard", "its greeting / PolyscopeVersion", clock) from None
        if not info["polyscope"]:
            raise RavlaError(f"UR controller {host}:{DASHBOARD_PORT} (dashboard) closed the connection")
    with _connect(host, RTDE_PORT, "RTDE", clock) as s:
        steps = [
            ("the protocol-version request", wire.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)),
            ("the controller-version request", wire.GET_URCONTROL_VERSION, b""),
            ("an output recipe", wire.SETUP_OUTPUTS, struct.pack(">d", 10.0) + b"timestamp"),
            ("start", wire.START, b""),
        ]
        for step, kind, payload in steps:
            try:
                clock.arm(s).sendall(wire.pack(kind, payload))
                got, body = _expect(s, kind, clock)
            except TimeoutError:
                raise _silent(host, RTDE_PORT, "RTDE", step, clock) from None
            except ConnectionError as exc:
                raise RavlaError(
                    f"UR controller {host}:{RTDE_PORT} (RTDE) dropped the connection at {step}: {exc}"
                ) from None
            if kind == wire.REQUEST_PROTOCOL_VERSION and not body[:1] == b"\x01":
                raise RavlaError(f"UR controller {host}:{RTDE_PORT} refused RTDE protocol version 2")
            if kind == wire.GET_URCONTROL_VERSION:
                info["controller"] = struct.unpack(">IIII", body[:16])
        try:
            while True:  # the first data package proves the controller streams state
                kind, _ = wire.recv_package(clock.arm(s))
                if kind == wire.DATA_PACKAGE:
                    break
            s.sendall(wire.pack(wire.PAUSE))
        except TimeoutError:
            raise _silent(host, RTDE_PORT, "RTDE", "with a data package after start", clock) from None
        except ConnectionError as exc:
            raise RavlaError(
                f"UR controller {host}:{RTDE_PORT} (RTDE) dropped the connection after start: {exc}"
            ) from None
    return info


def _expect(s: socket.socket, kind: int, clock: _Clock) -> tuple[int, bytes]:
    while True:
        got, body = wire.recv_package(clock.arm(s))
        if got == kind:
            return got, body
        # text messages may come first; anything else unexpected is skipped the same way
