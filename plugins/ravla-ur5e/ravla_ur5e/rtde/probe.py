"""A pre-flight check of a UR controller, in Python, with a timeout on every step.

``ur_rtde``'s constructors hold the GIL and block forever on a peer that accepts a connection and
never answers (measured with ur_rtde 1.6.5), so no thread can time them out. Before one is built, this
probe walks the same handshake they do -- the dashboard's greeting and PolyScope version, then
RTDE protocol version, controller version, an output recipe, start, one data package, pause --
and turns a silent or wrong peer into a RavlaError naming the port and the step.
"""

from __future__ import annotations

import socket
import struct
import time

from ravla.errors import RavlaError
from ravla_ur5e.rtde import wire

DASHBOARD_PORT, RTDE_PORT = 29999, 30004


def _connect(host: str, port: int, name: str, timeout: float) -> socket.socket:
    try:
        return socket.create_connection((host, port), timeout=timeout)
    except TimeoutError:
        raise RavlaError(f"UR controller {host}:{port} ({name}) did not accept a connection within {timeout:g} s") from None
    except OSError as exc:
        raise RavlaError(f"cannot reach UR controller {host}:{port} ({name}): {exc.strerror or exc}") from None


def _silent(host: str, port: int, name: str, step: str, timeout: float) -> RavlaError:
    return RavlaError(f"UR controller {host}:{port} ({name}) accepted the connection but did not answer "
                      f"{step} within {timeout:g} s; check that it is a UR controller and that {name} is enabled")


def probe(host: str, *, timeout: float = 3.0) -> dict[str, object]:
    """Check the dashboard and RTDE of ``host``; returns {"polyscope": str, "controller": (4,) tuple}."""
    info: dict[str, object] = {}
    with _connect(host, DASHBOARD_PORT, "dashboard", timeout) as s:
        f = s.makefile("rb")
        try:
            f.readline()
            info["greeting"] = "ok"
            s.sendall(b"PolyscopeVersion\n")
            info["polyscope"] = f.readline().decode(errors="replace").strip()
        except TimeoutError:
            raise _silent(host, DASHBOARD_PORT, "dashboard", "its greeting / PolyscopeVersion", timeout) from None
        if not info["polyscope"]:
            raise RavlaError(f"UR controller {host}:{DASHBOARD_PORT} (dashboard) closed the connection")
    with _connect(host, RTDE_PORT, "RTDE", timeout) as s:
        steps = [
            ("the protocol-version request", wire.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)),
            ("the controller-version request", wire.GET_URCONTROL_VERSION, b""),
            ("an output recipe", wire.SETUP_OUTPUTS, struct.pack(">d", 10.0) + b"timestamp"),
            ("start", wire.START, b""),
        ]
        for step, kind, payload in steps:
            try:
                s.sendall(wire.pack(kind, payload))
                got, body = _expect(s, kind)
            except TimeoutError:
                raise _silent(host, RTDE_PORT, "RTDE", step, timeout) from None
            except ConnectionError as exc:
                raise RavlaError(f"UR controller {host}:{RTDE_PORT} (RTDE) dropped the connection at {step}: {exc}") from None
            if kind == wire.REQUEST_PROTOCOL_VERSION and not body[:1] == b"\x01":
                raise RavlaError(f"UR controller {host}:{RTDE_PORT} refused RTDE protocol version 2")
            if kind == wire.GET_URCONTROL_VERSION:
                info["controller"] = struct.unpack(">IIII", body[:16])
        deadline = time.monotonic() + timeout
        try:
            while True:  # the first data package proves the controller streams state
                kind, _ = wire.recv_package(s)
                if kind == wire.DATA_PACKAGE:
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError
            s.sendall(wire.pack(wire.PAUSE))
        except TimeoutError:
            raise _silent(host, RTDE_PORT, "RTDE", "with a data package after start", timeout) from None
    return info


def _expect(s: socket.socket, kind: int) -> tuple[int, bytes]:
    while True:
        got, body = wire.recv_package(s)
        if got == kind:
            return got, body
        # text messages may come first; anything else unexpected is skipped the same way
