"""The process ur_rtde runs in: ``session.py`` starts it as ``python session_child.py FD``.

ur_rtde's constructors hold the GIL while they wait for the controller, so no thread of the
process that calls them can give up on a controller that stops answering; a process can be
killed. This one builds RTDEReceiveInterface, then RTDEControlInterface, telling the parent
which one it is in before each (``("stage", name)``), then ``("ready", None)`` or
``("error", name, message)``; after that it answers ``(id, target, method, args)`` requests with
``(id, ok, value-or-message)``. Control calls run on threads of their own (a moveJ blocks, a stop
must still get through); receive getters and isConnected read ur_rtde's cached state and are
answered in turn. It imports only the standard library and ur_rtde, so it starts quickly, and it
dies with its parent (PR_SET_PDEATHSIG), so a parent that was killed leaves no session behind.
"""

from __future__ import annotations

import ctypes
import os
import sys
import threading
from multiprocessing.connection import Connection

PR_SET_PDEATHSIG, SIGKILL = 1, 9


def _die_with_parent(parent: int) -> None:
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, SIGKILL)
    except (OSError, AttributeError):  # not Linux: the EOF on the pipe still ends the request loop
        pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(0)


def main(argv: list[str]) -> None:
    conn = Connection(int(argv[1]))
    _die_with_parent(int(argv[2]))
    lock = threading.Lock()

    def send(msg: object) -> None:
        with lock:
            conn.send(msg)

    try:
        _, opts = conn.recv()
    except (EOFError, OSError):
        os._exit(0)
    try:
        import rtde_control
        import rtde_receive
    except ImportError as exc:
        send(("error", "import", f"ur_rtde is not importable in {sys.executable} ({exc})"))
        os._exit(1)
    flags = rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
    flags |= getattr(rtde_control.RTDEControlInterface, "FLAG_NO_EXT_FT", 0)
    objects: dict[str, object] = {}
    builders = (
        ("receive", lambda: rtde_receive.RTDEReceiveInterface(opts["host"], opts["hz"], opts["variables"])),
        ("control", lambda: rtde_control.RTDEControlInterface(opts["host"], opts["hz"], flags)),
    )
    for name, build in builders:
        send(("stage", name))
        try:
            objects[name] = build()
        except Exception as exc:  # ur_rtde raises RuntimeError on a refused or failed handshake
            send(("error", name, f"{type(exc).__name__}: {exc}"))
            os._exit(1)
    send(("ready", None))

    def run(rid: int, target: str, method: str, args: tuple) -> None:
        try:
            reply = (rid, True, getattr(objects[target], method)(*args))
        except BaseException as exc:  # the parent gets it as one line
            reply = (rid, False, f"{type(exc).__name__}: {exc}")
        try:
            send(reply)
        except OSError:
            pass

    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg[0] == "exit":
            break
        if msg[1] == "receive" or msg[2] == "isConnected":
            run(*msg)
        else:
            threading.Thread(target=run, args=msg, daemon=True).start()
    os._exit(0)  # never wait behind a call stuck on the controller; the kernel closes the sockets


if __name__ == "__main__":
    main(sys.argv)
