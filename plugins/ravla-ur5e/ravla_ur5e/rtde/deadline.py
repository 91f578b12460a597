"""Client calls with a deadline.

``bounded`` runs a call on a thread of its own and gives up on it after its timeout. The arm's
ur_rtde calls no longer need it -- they go to the session process (``session.py``), whose answers
are awaited with a timeout, because ur_rtde's constructors hold the GIL and no thread can time
them out -- but any other blocking call that releases the GIL can use it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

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
