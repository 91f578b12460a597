"""One episode on the real arm, with the twin's action and observation (``ravla_ur5e.env``).

Action (7,): TCP delta in the task frame [dx, dy, dz] (m, clipped to +-MAX_DPOS), axis-angle
[drx, dry, drz] applied on the left (norm clipped to MAX_DROT), gripper -1 open .. +1 closed.
A step sends one servoL toward measured pose + delta (through the arm's safety limits) and then
waits out the rest of the 10 Hz period, so the loop runs at the rate the policy was trained at.

State (13,): joints (6), TCP position (3), rotvec(TOOL_DOWN^T R) (3), gripper gap (1, m).
Images come from ``cameras`` (a callable returning {camera: uint8 (H, W, 3)}); ur_rtde has no
camera, so without one the frames are black and a warning says so once.

``hold_action()`` is the action of a step on which the arm was held instead (no motion, the
gripper as last commanded): ``ravla run`` records it for the step at which the policy failed.

Success and the sub-goal cannot be sensed on the real arm; the operator marks them
(``mark(success=..., subgoal=...)``, or ``ravla run``'s prompt), as the paper's trials were judged.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ravla.embodiment import TaskInfo
from ravla.errors import RavlaError
from ravla_ur5e import robot
from ravla_ur5e.rtde import kinematics as kin
from ravla_ur5e.rtde.arm import ArmOptions, RtdeArm, base_to_task

log = logging.getLogger(__name__)

MAX_DPOS = 0.05  # m per step, as the twin (ravla_ur5e.env.MAX_DPOS)
MAX_DROT = 0.5  # rad per step, as the twin (ravla_ur5e.env.MAX_DROT)
TRACK_TOL = 0.01  # m, as the twin (ravla_ur5e.env.TRACK_TOL): within it, deltas add to the last target
GRIPPER_STROKE = 0.085  # m, the 2F-85's opening

CameraSource = Callable[[], dict[str, np.ndarray]]


class RtdeEnv:
    """The Env protocol (ravla.embodiment.Env) on a connected RtdeArm."""

    def __init__(
        self,
        task: TaskInfo,
        arm: RtdeArm,
        *,
        cameras: tuple[str, ...] = (),
        image_size: tuple[int, int] = (96, 96),
        camera_source: CameraSource | None = None,
        move_home: bool = True,
    ):
        self.task, self.arm = task, arm
        self.cameras, self.image_size = tuple(cameras), tuple(image_size)
        self.camera_source = camera_source
        self.move_home = move_home
        self.steps = 0
        self._success = False
        self._subgoal = False
        self._next = 0.0
        self._target: tuple[np.ndarray, np.ndarray] | None = None  # last commanded (pos, rot)
        self._grip = -1.0  # last gripper command, -1 open .. +1 closed (reset() opens it)
        self._warned = False

    def reset(self) -> dict[str, Any]:
        if self.move_home:
            self.arm.move_home()
        self.arm.grip(0.0)
        self._grip = -1.0
        self.steps, self._success, self._subgoal = 0, False, False
        self._next = time.monotonic()
        self._target = None
        return self.observe()

    def step(self, action: np.ndarray) -> dict[str, Any]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            raise RavlaError(f"action must be 7 numbers [dx,dy,dz,drx,dry,drz,gripper], got shape {a.shape}")
        if not np.isfinite(a).all():
            raise RavlaError(f"non-finite action at step {self.steps}: {a.tolist()}; nothing was sent to the arm")
        dpos = np.clip(a[:3], -MAX_DPOS, MAX_DPOS)
        drot = a[3:6]
        n = float(np.linalg.norm(drot))
        if n > MAX_DROT:
            drot = drot * (MAX_DROT / n)
        pos, rot = self.arm.tcp()
        # as the twin: a delta adds to the last target while the arm tracks it, so the servo lag of
        # one step is not lost at every step; held back (a contact), it adds to the measured pose
        if self._target is not None and np.linalg.norm(self._target[0] - pos) < TRACK_TOL:
            pos, rot = self._target
        sent = self.arm.servo(pos + dpos, kin.rotvec_to_matrix(drot) @ rot)
        self._target = base_to_task(sent)  # what the safety limits let through
        self._grip = float(np.clip(a[6], -1.0, 1.0))
        self.arm.grip((self._grip + 1.0) / 2.0)
        self.steps += 1
        # hold the control rate: the next step starts one period after this one was due
        self._next = max(self._next + self.arm.dt, time.monotonic() - self.arm.dt)
        time.sleep(max(0.0, self._next - time.monotonic()))
        return self.observe()

    def hold_action(self) -> np.ndarray:
        """(7,) float32: no motion, the gripper as last commanded -- what a held step did."""
        return np.array([0.0] * 6 + [self._grip], dtype=np.float32)

    def mark(self, *, success: bool | None = None, subgoal: bool | None = None) -> None:
        """The operator's judgement of this episode."""
        if success is not None:
            self._success = bool(success)
        if subgoal is not None:
            self._subgoal = bool(subgoal)

    def success(self) -> bool:
        return self._success

    def subgoal(self) -> bool:
        return self._subgoal or self._success

    def close(self) -> None:
        self.arm.pause()

    def observe(self) -> dict[str, Any]:
        return {"images": self._images(), "state": self.state(), "instruction": self.task.instruction}

    def state(self) -> np.ndarray:
        """float32 (13,), as the twin's."""
        pos, rot = self.arm.tcp()
        r = kin.matrix_to_rotvec(robot.TOOL_DOWN.T @ rot)
        gap = GRIPPER_STROKE * (1.0 - self.arm.gripper_opening())
        return np.concatenate([self.arm.joints(), pos, r, [gap]]).astype(np.float32)

    def _images(self) -> dict[str, np.ndarray]:
        if self.camera_source is not None:
            images = self.camera_source()
            missing = [c for c in self.cameras if c not in images]
            if missing:
                raise RavlaError(f"camera source gave no '{missing[0]}' frame; cameras: {', '.join(self.cameras)}")
            return {c: np.asarray(images[c], dtype=np.uint8) for c in self.cameras}
        if not self._warned and self.cameras:
            log.warning("no camera source for the real arm: cameras %s send black frames", ", ".join(self.cameras))
            self._warned = True
        return {c: np.zeros((*self.image_size, 3), dtype=np.uint8) for c in self.cameras}


def connect_env(
    task: TaskInfo,
    arm_options: ArmOptions | dict[str, Any],
    *,
    cameras: tuple[str, ...] = (),
    image_size: tuple[int, int] | int = (96, 96),
    camera_source: CameraSource | None = None,
    move_home: bool = True,
) -> RtdeEnv:
    """Connect to the arm and return an Env for ``task`` (``ravla_ur5e.rtde.make_env`` calls this).
    ``env.close()`` pauses the arm; ``env.arm.close()`` disconnects it."""
    opts = arm_options if isinstance(arm_options, ArmOptions) else ArmOptions.model_validate(arm_options)
    size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    arm = RtdeArm(opts).connect()
    return RtdeEnv(task, arm, cameras=cameras, image_size=size, camera_source=camera_source, move_home=move_home)
