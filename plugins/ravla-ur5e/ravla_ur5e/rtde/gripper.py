"""The Robotiq 2F-85 over the URCap's socket (port 63352), with a timeout on every exchange.

A line protocol: ``SET VAR VAL [VAR VAL ...]`` is answered ``ack``; ``GET VAR`` is answered
``VAR VAL``. Variables used: ACT (activate), GTO (go to), POS (target 0 open .. 255 closed), SPE,
FOR (speed, force 0..255); read back POS (measured), STA (3 = activated), OBJ (3 = at rest).
"""

from __future__ import annotations

import socket
import time

from ravla.errors import RavlaError

PORT = 63352


class GripperLinkError(RavlaError):
    """The gripper's socket went silent or closed: the link, not a refused command."""


class Gripper:
    def __init__(self, host: str, *, timeout: float = 2.0, speed: int = 255, force: int = 128):
        self.host, self.timeout, self.speed, self.force = host, timeout, speed, force
        self._sock: socket.socket | None = None
        self._file = None

    def connect(self) -> Gripper:
        try:
            self._sock = socket.create_connection((self.host, PORT), timeout=self.timeout)
        except OSError as exc:
            raise RavlaError(
                f"cannot reach the Robotiq gripper at {self.host}:{PORT}: {exc}; "
                "is the Robotiq URCap installed and running?"
            ) from None
        self._file = self._sock.makefile("rb")
        return self

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _ask(self, line: str) -> str:
        if self._sock is None:
            raise GripperLinkError("gripper not connected")
        try:
            self._sock.sendall(line.encode() + b"\n")
            answer = self._file.readline().decode(errors="replace").strip()
        except TimeoutError:
            raise GripperLinkError(
                f"Robotiq gripper at {self.host}:{PORT} did not answer '{line}' within {self.timeout:g} s"
            ) from None
        except OSError as exc:
            raise GripperLinkError(f"Robotiq gripper at {self.host}:{PORT} connection lost: {exc}") from None
        if not answer:
            raise GripperLinkError(f"Robotiq gripper at {self.host}:{PORT} closed the connection")
        return answer

    def set(self, **values: int) -> None:
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in values.items())
        if self._ask(line) != "ack":
            raise RavlaError(f"Robotiq gripper refused '{line}'")

    def get(self, var: str) -> int:
        answer = self._ask(f"GET {var}").split()
        if len(answer) != 2 or answer[0] != var:
            raise RavlaError(f"Robotiq gripper sent '{' '.join(answer)}' to 'GET {var}'")
        return int(answer[1])

    def activate(self, wait: float = 5.0) -> None:
        """Activate (ACT 1) and wait for STA 3."""
        if self.get("STA") == 3:
            return
        self.set(ACT=1)
        end = time.monotonic() + wait
        while self.get("STA") != 3:
            if time.monotonic() > end:
                raise RavlaError(f"Robotiq gripper at {self.host} did not finish activating within {wait:g} s")
            time.sleep(0.05)

    def move(self, position: int) -> None:
        """Go to ``position`` (0 open .. 255 closed) without waiting."""
        self.set(POS=max(0, min(255, int(position))), SPE=self.speed, FOR=self.force, GTO=1)

    def position(self) -> int:
        return self.get("POS")
