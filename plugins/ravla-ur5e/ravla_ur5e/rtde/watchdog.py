"""The watchdog: stops the arm when actions go stale or the link drops.

A thread checks, every ``poll`` seconds, that an action was fed within ``deadline`` seconds and
that ``connected()`` still holds (ur_rtde's ``servoL`` can return True after the controller has
died while ``isConnected()`` is already False). The first failure calls ``on_trip(reason)``
once -- the backend's servoStop-then-stopScript -- and latches: ``tripped`` names the reason,
``link_lost`` says whether it was the link (not a stale action).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class Watchdog:
    def __init__(
        self, deadline: float, on_trip: Callable[[str], None], connected: Callable[[], bool], poll: float = 0.02
    ):
        self.deadline, self.poll = deadline, poll
        self._on_trip, self._connected = on_trip, connected
        self._last = time.monotonic()
        self._armed = False
        self._stop = threading.Event()
        self.tripped: str | None = None
        self.link_lost = False
        self._thread = threading.Thread(target=self._run, daemon=True, name="ur-watchdog")
        self._thread.start()

    def feed(self) -> None:
        """A fresh action arrived; the first feed arms the deadline."""
        self._last = time.monotonic()
        self._armed = True

    def pause(self) -> None:
        """Between episodes the arm is still and nobody acts: do not trip on staleness."""
        self._armed = False

    def close(self) -> None:
        self._stop.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.wait(self.poll):
            if self.tripped:
                return
            reason = None
            try:
                if not self._connected():
                    reason = "the controller link dropped (isConnected() is False)"
            except Exception as exc:  # a check that cannot run is a lost link too
                reason = f"the connection check failed ({type(exc).__name__}: {exc})"
            self.link_lost = reason is not None
            if reason is None and self._armed:
                age = time.monotonic() - self._last
                if age > self.deadline:
                    reason = f"no fresh action for {age:.2f} s (deadline {self.deadline:g} s)"
            if reason:
                self.tripped = reason
                log.error("watchdog: %s; stopping the arm", reason)
                try:
                    self._on_trip(reason)
                except Exception:
                    log.exception("watchdog: stopping the arm failed")
                return
