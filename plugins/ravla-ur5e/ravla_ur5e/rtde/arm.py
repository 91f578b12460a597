"""The real UR5e through ur_rtde: state from RTDEReceiveInterface, servoL through
RTDEControlInterface, the Robotiq 2F-85 over its socket, behind safety limits and a watchdog.

Poses at this interface are in the twin's task frame (``ravla_ur5e.robot.BASE_TO_TASK``: the UR
base turned by pi about z, x pointing into the workspace), TCP at the grasp point
(``robot.TCP_OFFSET`` past the flange, set on the controller with ``setTcp``), so a policy trained
in the twin commands the same poses here.

Every client call but the constructors runs with a deadline (``deadline.py``); the constructors
hold the GIL and hang on a silent peer, so ``probe.py`` checks the controller first. The stop
path -- servoStop, then stopScript -- is the same for the watchdog, ``close()`` and Ctrl-C, and
never waits behind a hung call.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
from pydantic import Field

from ravla.errors import RavlaError
from ravla.registry import Options as PluginOptions
from ravla_ur5e import robot
from ravla_ur5e.rtde import kinematics as kin
from ravla_ur5e.rtde.deadline import bounded
from ravla_ur5e.rtde.gripper import Gripper
from ravla_ur5e.rtde.probe import probe
from ravla_ur5e.rtde.safety import Safety
from ravla_ur5e.rtde.watchdog import Watchdog

log = logging.getLogger(__name__)

STATE_VARIABLES = ["timestamp", "actual_q", "actual_TCP_pose", "actual_TCP_speed", "runtime_state",
                   "robot_mode", "safety_mode", "safety_status_bits", "robot_status_bits"]
PLAYING = 2  # runtime_state


class ArmOptions(PluginOptions):
    """How to reach the arm and the limits it runs under."""

    host: str = "192.168.1.10"  # the controller's address
    control_hz: float = Field(10.0, gt=0)  # policy rate, appendix C of the paper
    rtde_hz: float = Field(500.0, gt=0, le=500)  # RTDE rate of an e-Series controller
    servo_lookahead: float = Field(0.1, ge=0.03, le=0.2)  # servoL lookahead_time (ur_rtde's example value)
    servo_gain: float = Field(300.0, ge=100, le=2000)  # servoL gain (ur_rtde's example value)
    # workspace box in the task frame, m: the twin's table area in front of the robot, above the table
    workspace_lo: tuple[float, float, float] = (0.20, -0.40, 0.02)
    workspace_hi: tuple[float, float, float] = (0.80, 0.40, 0.55)
    max_linear_speed: float = Field(0.25, gt=0)  # m/s at the TCP, the common collaborative limit (ISO/TS 15066 practice)
    max_angular_speed: float = Field(1.0, gt=0)  # rad/s
    action_deadline: float = Field(0.5, gt=0)  # s without a fresh action before the watchdog stops the arm (5 periods)
    call_timeout: float = Field(1.0, gt=0)  # s for one client call
    connect_timeout: float = Field(3.0, gt=0)  # s for each step of the pre-flight probe
    move_timeout: float = Field(20.0, gt=0)  # s for a moveJ home
    tcp_offset: float = robot.TCP_OFFSET  # m, flange to grasp point
    gripper: bool = True  # a Robotiq 2F-85 on the URCap socket
    home: tuple[float, ...] = tuple(robot.HOME)  # (6,) rad, where reset() moves the arm


def base_to_task(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(6,) UR base-frame pose -> task-frame position (3,), rotation (3, 3)."""
    B = robot.BASE_TO_TASK
    return B @ np.asarray(pose[:3]), B @ kin.rotvec_to_matrix(pose[3:])


def task_to_base(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Task-frame position (3,), rotation (3, 3) -> (6,) UR base-frame pose."""
    B = robot.BASE_TO_TASK.T
    return np.concatenate([B @ pos, kin.matrix_to_rotvec(B @ rot)])


class RtdeArm:
    """One connection to one arm. ``connect()``, then ``tcp()`` / ``servo()`` / ``grip()``, then ``close()``."""

    def __init__(self, options: ArmOptions):
        self.o = options
        self.dt = 1.0 / options.control_hz
        lo, hi = np.array(options.workspace_lo), np.array(options.workspace_hi)
        self.safety = Safety(lo, hi, options.max_linear_speed, options.max_angular_speed)
        self.receive: Any = None
        self.control: Any = None
        self.gripper: Gripper | None = None
        self.watchdog: Watchdog | None = None
        self.stopped: str | None = None  # why the arm was stopped; no motion is sent after that
        self._stop_lock = threading.Lock()
        self.info: dict[str, Any] = {}

    # -- connection ---------------------------------------------------------------------------
    def connect(self) -> "RtdeArm":
        import rtde_control
        import rtde_receive

        o = self.o
        self.info = probe(o.host, timeout=o.connect_timeout)
        try:
            try:
                self.receive = rtde_receive.RTDEReceiveInterface(o.host, o.rtde_hz, STATE_VARIABLES)
                flags = rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
                flags |= getattr(rtde_control.RTDEControlInterface, "FLAG_NO_EXT_FT", 0)
                self.control = rtde_control.RTDEControlInterface(o.host, o.rtde_hz, flags)
            except RuntimeError as exc:
                raise RavlaError(f"ur_rtde could not connect to {o.host}: {exc}") from None
            if not self._call("isProgramRunning", self.control.isProgramRunning):
                raise RavlaError(f"the ur_rtde control script is not running on {o.host}; is the arm in remote control?")
            self._call("setTcp", self.control.setTcp, [0.0, 0.0, o.tcp_offset, 0.0, 0.0, 0.0])
            time.sleep(3.0 / o.rtde_hz)  # the pose streamed next is the new TCP's
            if o.gripper:
                self.gripper = Gripper(o.host, timeout=o.call_timeout).connect()
                self.gripper.activate()
        except BaseException:
            self.close()  # what was opened is stopped and disconnected
            raise
        self.watchdog = Watchdog(o.action_deadline, self.stop, self.connected)
        log.info("connected to UR controller %s (%s)", o.host, self.info.get("polyscope"))
        return self

    def connected(self) -> bool:
        return bool(self.control is not None and self.control.isConnected() and self.receive.isConnected())

    def _call(self, what: str, fn: Any, *args: Any, timeout: float | None = None) -> Any:
        return bounded(fn, *args, timeout=timeout or self.o.call_timeout, what=f"{what} on {self.o.host}")

    # -- state --------------------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """(6,) base-frame TCP pose as the controller reports it."""
        return np.array(self._call("getActualTCPPose", self.receive.getActualTCPPose), dtype=np.float64)

    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        """Task-frame TCP position (3,), rotation (3, 3)."""
        return base_to_task(self.tcp_pose())

    def joints(self) -> np.ndarray:
        return np.array(self._call("getActualQ", self.receive.getActualQ), dtype=np.float64)

    def runtime_state(self) -> int:
        return int(self._call("getRuntimeState", self.receive.getRuntimeState))

    def gripper_opening(self) -> float:
        """0 open .. 1 closed, as measured; 0 without a gripper."""
        return self.gripper.position() / 255.0 if self.gripper else 0.0

    # -- motion -------------------------------------------------------------------------------
    def _check(self) -> None:
        if self.stopped:
            raise RavlaError(f"the arm was stopped ({self.stopped}); reconnect to continue")
        if self.watchdog and self.watchdog.tripped:
            raise RavlaError(f"watchdog stopped the arm: {self.watchdog.tripped}")

    def servo(self, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """servoL toward a task-frame position (3,), rotation (3, 3), limited by ``safety``; returns the (6,) base pose sent."""
        self._check()
        cur_pos, cur_rot = self.tcp()
        current = np.concatenate([cur_pos, kin.matrix_to_rotvec(cur_rot)])
        asked = np.concatenate([np.asarray(pos, dtype=np.float64), kin.matrix_to_rotvec(np.asarray(rot))])
        safe = self.safety.limit(asked, current, self.dt)  # all limits in the task frame
        target = task_to_base(safe[:3], kin.rotvec_to_matrix(safe[3:]))
        ok = self._call("servoL", self.control.servoL, list(target), 0.5, 0.5, self.dt,
                        self.o.servo_lookahead, self.o.servo_gain)
        if self.watchdog:
            self.watchdog.feed()
        if not ok:
            raise RavlaError(f"controller {self.o.host} refused servoL (is the control script still running?)")
        return target

    def grip(self, closed: float) -> None:
        """Command the gripper: 0 open .. 1 closed."""
        self._check()
        if self.gripper:
            self.gripper.move(round(float(np.clip(closed, 0.0, 1.0)) * 255))

    def move_home(self) -> None:
        """moveJ to ``home`` (blocking, bounded by ``move_timeout``); the watchdog rests meanwhile."""
        self._check()
        if self.watchdog:
            self.watchdog.pause()
        ok = self._call("moveJ", self.control.moveJ, list(self.o.home), 0.5, 0.5, False, timeout=self.o.move_timeout)
        if not ok:
            raise RavlaError(f"controller {self.o.host} did not complete moveJ home")

    def pause(self) -> None:
        """Hold still between episodes: servoStop, and the watchdog stops expecting actions."""
        if self.watchdog:
            self.watchdog.pause()
        if not self.stopped and self.control is not None:
            try:
                self._call("servoStop", self.control.servoStop, 2.0)
            except Exception as exc:
                log.warning("servoStop failed: %s", exc)

    # -- stopping -----------------------------------------------------------------------------
    def stop(self, reason: str = "stop requested") -> None:
        """servoStop, then stopScript; idempotent, never raises, each call bounded."""
        with self._stop_lock:
            if self.stopped or self.control is None:
                return
            self.stopped = reason
        log.warning("stopping the arm on %s: %s", self.o.host, reason)
        for what, fn, args in (("servoStop", self.control.servoStop, (2.0,)), ("stopScript", self.control.stopScript, ())):
            try:
                self._call(what, fn, *args)
            except Exception as exc:  # the link may be gone: the next step must still be tried
                log.error("%s failed while stopping: %s", what, exc)

    def close(self) -> None:
        self.stop("closing")
        if self.watchdog:
            self.watchdog.close()
        for what, obj in (("control.disconnect", self.control), ("receive.disconnect", self.receive)):
            if obj is not None:
                try:
                    self._call(what, obj.disconnect, timeout=1.5)
                except Exception as exc:
                    log.warning("%s failed: %s", what, exc)
        if self.gripper:
            self.gripper.close()

    def __enter__(self) -> "RtdeArm":
        return self.connect()

    def __exit__(self, *exc: Any) -> None:
        self.close()
