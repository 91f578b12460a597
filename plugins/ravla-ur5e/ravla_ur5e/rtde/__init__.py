"""The real UR5e through ur_rtde: the ``rtde`` backend of the UR5e embodiment.

``make_env`` is what ``ravla_ur5e.embodiment.UR5e.make_env`` calls for ``backend: rtde``; the
embodiment's ``rtde`` options are ``arm.ArmOptions`` (host, limits, watchdog deadline, ...) plus
``cameras_from: "package.module:function"``, a callable returning {camera: uint8 (H, W, 3)}.

Parts: ``arm`` (ur_rtde client behind ``safety`` and ``watchdog``, the controller checked first by
``probe``), ``session`` (ur_rtde in a process of its own, ``session_child``, so every connection
attempt and call ends within its timeout), ``gripper`` (Robotiq 2F-85 socket), ``env`` (the twin's
action/observation on the real arm), ``kinematics`` (UR5e DH, numpy), ``loopback`` (a controller
speaking the real protocols, for tests and dry runs), ``wire`` (RTDE), ``latency`` (per-call timing).
"""

from __future__ import annotations

import importlib
from typing import Any

from ravla.errors import RavlaError


def make_env(embodiment: Any, task: str, seed: int, *, render: bool = True) -> Any:
    """Connect to the arm named by ``embodiment.options.rtde`` and return an Env for ``task``.

    ``seed`` has no meaning on a real arm (it is recorded by the caller); ``render=False`` sends no
    images. ``env.close()`` holds the arm between episodes; ``env.arm.close()`` disconnects.
    """
    from ravla_ur5e.rtde.arm import ArmOptions
    from ravla_ur5e.rtde.env import connect_env

    tasks = embodiment.tasks()
    if task not in tasks:
        raise RavlaError(f"unknown ur5e task '{task}'; tasks: {', '.join(tasks)}", where="tasks")
    raw = dict(embodiment.options.rtde)
    source = raw.pop("cameras_from", None)
    camera_source = _load_callable(source) if source else None
    opts = ArmOptions.model_validate(raw)
    cameras = tuple(embodiment.options.cameras) if render else ()
    return connect_env(
        tasks[task], opts, cameras=cameras, image_size=embodiment.options.image_size, camera_source=camera_source
    )


def _load_callable(target: str) -> Any:
    mod, _, attr = str(target).partition(":")
    try:
        fn = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError, ValueError) as exc:
        raise RavlaError(f"cannot load camera source '{target}': {exc}", where="embodiment.rtde.cameras_from") from None
    if not callable(fn):
        raise RavlaError(f"camera source '{target}' is not callable", where="embodiment.rtde.cameras_from")
    return fn
