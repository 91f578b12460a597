"""Which OpenGL backend MuJoCo renders with: EGL, else OSMesa, chosen before mujoco is imported.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is imported, and PyOpenGL binds its platform
once too, so a failed EGL context cannot be retried as OSMesa in the same process. The choice is
therefore probed in a short child process (about half a second, once per process; children
inherit the result through the environment). A ``MUJOCO_GL`` the user set is respected as is.

Every module of this package that imports mujoco (or mink) calls :func:`choose` first.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys

from ravla.errors import RavlaError

log = logging.getLogger(__name__)

BACKENDS = ("egl", "osmesa")  # tried in this order
_PROBE = (
    "import mujoco\n"
    "ctx = mujoco.GLContext(16, 16)\n"
    "ctx.make_current()\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\".1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "d = mujoco.MjData(m)\n"
    "r.update_scene(d)\n"
    "r.render()\n"
)
_failure: str | None = None  # why no backend works, when none does


def _probe(backend: str) -> str | None:
    """None when ``backend`` renders in a child process, else the reason it does not."""
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    if res.returncode == 0:
        return None
    lines = (res.stderr or res.stdout).strip().splitlines()
    return lines[-1] if lines else f"exit status {res.returncode}"


def choose() -> str | None:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) to the first backend that works; returns it.

    Does nothing when the user set ``MUJOCO_GL`` or mujoco is already imported. When no backend
    works, rendering is left disabled and :func:`require` raises the reason; physics still runs.
    """
    global _failure
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        log.debug("mujoco already imported; rendering uses whatever it chose")
        return None
    reasons = []
    for backend in BACKENDS:
        why = _probe(backend)
        if why is None:
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            log.info("MuJoCo renders with MUJOCO_GL=%s", backend)
            return backend
        reasons.append(f"{backend}: {why}")
    _failure = "; ".join(reasons)
    os.environ["MUJOCO_GL"] = "disable"  # physics-only; require() explains why
    log.warning("no OpenGL backend for MuJoCo works (%s); rendering disabled", _failure)
    return None


def require() -> None:
    """Raise a RavlaError saying why rendering cannot work, if it cannot."""
    if _failure is not None:
        raise RavlaError(
            "MuJoCo cannot render: neither EGL nor OSMesa works "
            f"({_failure}); install libegl1 or libosmesa6, or set MUJOCO_GL, or use render=False"
        )
