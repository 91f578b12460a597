"""Client calls with a deadline.

ur_rtde's methods release the GIL, so a call that hangs on a dead or silent controller can be
left behind on its own thread while the caller gets a clear error in time. (Its constructors do
not release the GIL; ``probe.py`` checks the peer before one is called.)
"""

from __future__ import annotations

import threading
from typing import Any, Callable

from ravla.errors import RavlaError


class ControllerTimeout(RavlaError):
    """A call to the UR controller did not return within its deadline."""


def bounded(fn: Callable[..., Any], *args: Any, timeout: float, what: str) -> Any:
    """``fn(*args)`` on a daemon thread; its result, its exception, or ControllerTimeout after ``timeout`` s."""
    box: dict[str, Any] = {}
    done = threading.Event()

    def run() -> None:
        try:
            box["value"] = fn(*args)
        except BaseException as exc:  # handed to the caller
            box["error"] = exc
        finally:
            done.set()

    threading.Thread(target=run, daemon=True, name=f"ur-call-{what}").start()
    if not done.wait(timeout):
        raise ControllerTimeout(f"{what} did not return within {timeout:g} s; is the controller reachable and running?")
    if "error" in box:
        raise box["error"]
    return box.get("value")
