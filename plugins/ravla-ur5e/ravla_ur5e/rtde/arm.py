"""The real UR5e through ur_rtde: state from RTDEReceiveInterface, servoL through
RTDEControlInterface, the Robotiq 2F-85 over its socket, behind safety limits and a watchdog.

Poses at this interface are in the twin's task frame (``ravla_ur5e.robot.BASE_TO_TASK``: the UR
base turned by pi about z, x pointing into the workspace), TCP at the grasp point
(``robot.TCP_OFFSET`` past the flange, set on the controller with ``setTcp``), so a policy trained
in the twin commands the same poses here.

ur_rtde runs in a process of its own (``session.py``): its constructors hold the GIL while they
wait for the controller, so only a process can be abandoned when a controller answers the
pre-flight probe (``probe.py``) and then goes silent. The whole connection attempt -- probe, both
ur_rtde handshakes, setTcp, the gripper -- ends within ``connect_timeout``; every later call
within its own timeout. A failed call whose cause is the link (the session process ended,
``isConnected()`` false, the watchdog saw it drop) is a ``LinkLost`` that says so. The stop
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
from ravla_ur5e.rtde.gripper import Gripper, GripperLinkError
from ravla_ur5e.rtde.probe import probe
from ravla_ur5e.rtde.safety import Safety
from ravla_ur5e.rtde.session import LinkLost, Remote, RemoteMethod, RtdeSession
from ravla_ur5e.rtde.watchdog import Watchdog

log = logging.getLogger(__name__)

STATE_VARIABLES = [
    "timestamp",
    "actual_q",
    "actual_TCP_pose",
    "actual_TCP_speed",
    "runtime_state",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "robot_status_bits",
]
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
    max_linear_speed: float = Field(
        0.25, gt=0
    )  # m/s at the TCP, the common collaborative limit (ISO/TS 15066 practice)
    max_angular_speed: float = Field(1.0, gt=0)  # rad/s
    action_deadline: float = Field(0.5, gt=0)  # s without a fresh action before the watchdog stops the arm (5 periods)
    call_timeout: float = Field(1.0, gt=0)  # s for one client call
    connect_timeout: float = Field(10.0, gt=0)  # s for the whole connection attempt (probe, ur_rtde, setTcp, gripper)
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
        self.session: RtdeSession | None = None
        self.receive: Any = None  # Remote proxies of the session's ur_rtde objects
        self.control: Any = None
        self.gripper: Gripper | None = None
        self.watchdog: Watchdog | None = None
        self.stopped: str | None = None  # why the arm was stopped; no motion is sent after that
        self._stop_lock = threading.Lock()
        self.info: dict[str, Any] = {}

    # -- connection ---------------------------------------------------------------------------
    def connect(self) -> RtdeArm:
        """Probe, start ur_rtde in its process, set the TCP, activate the gripper: all within ``connect_timeout``."""
        o = self.o
        end = time.monotonic() + o.connect_timeout

        def left(cap: float | None = None) -> float:
            rest = end - time.monotonic()
            if rest <= 0:
                raise RavlaError(
                    f"connecting to the UR controller {o.host} took longer than the connect_timeout "
                    f"of {o.connect_timeout:g} s; the attempt was abandoned"
                )
            return min(rest, cap) if cap else rest

        self.info = probe(o.host, timeout=left(), budget=o.connect_timeout)
        try:
            self.session = RtdeSession(o.host, o.rtde_hz, STATE_VARIABLES)
            self.session.start(timeout=left(), budget=o.connect_timeout)
            self.receive = Remote(self.session, "receive", o.call_timeout)
            self.control = Remote(self.session, "control", o.call_timeout)
            if not self._call("isProgramRunning", self.control.isProgramRunning, timeout=left(o.call_timeout)):
                raise RavlaError(
                    f"the ur_rtde control script is not running on {o.host}; is the arm in remote control?"
                )
            self._call(
                "setTcp", self.control.setTcp, [0.0, 0.0, o.tcp_offset, 0.0, 0.0, 0.0], timeout=left(o.call_timeout)
            )
            time.sleep(3.0 / o.rtde_hz)  # the pose streamed next is the new TCP's
            if o.gripper:
                self.gripper = Gripper(o.host, timeout=left(o.call_timeout)).connect()
                self.gripper.activate(wait=left())
        except BaseException:
            self.close()  # what was opened is stopped and disconnected, the session process ended
            raise
        self.watchdog = Watchdog(o.action_deadline, self.stop, self.connected)
        log.info("connected to UR controller %s (%s)", o.host, self.info.get("polyscope"))
        return self

    def connected(self) -> bool:
        if self.session is not None and self.session.lost:
            return False
        return bool(self.control is not None and self.control.isConnected() and self.receive.isConnected())

    def _call(self, what: str, fn: Any, *args: Any, timeout: float | None = None, explain: bool = True) -> Any:
        """``fn(*args)`` within ``timeout`` (default ``call_timeout``); a failure caused by the link is a LinkLost."""
        timeout = timeout or self.o.call_timeout
        label = f"{what} on {self.o.host}"
        try:
            if isinstance(fn, RemoteMethod):
                return fn.call(args, timeout=timeout, what=label)
            return bounded(fn, *args, timeout=timeout, what=label)
        except LinkLost:
            raise
        except RavlaError as exc:
            if not explain:
                raise
            link = self._link_problem()
            if link is None:
                raise
            raise self._lost(f"{label} failed ({exc}); {link}") from None

    def _link_problem(self) -> str | None:
        """Why the link to the controller is down, or None while it is up."""
        if self.session is not None and self.session.lost:
            return self.session.lost
        if self.watchdog is not None and self.watchdog.tripped and self.watchdog.link_lost:
            return self.watchdog.tripped
        try:
            up = bool(self.control.isConnected.call((), timeout=0.5)) and bool(
                self.receive.isConnected.call((), timeout=0.5)
            )
        except (RavlaError, AttributeError) as exc:
            return f"the connection check failed ({exc})"
        return None if up else "isConnected() is False"

    def _lost(self, detail: str) -> LinkLost:
        """Stop the arm (as far as the link allows) and return the LinkLost naming ``detail``."""
        msg = f"lost the link to the UR controller {self.o.host}:30004 (RTDE): {detail}; the arm was stopped"
        self.stop(msg)
        return LinkLost(msg)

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
        return self._grip_call(self.gripper.position) / 255.0 if self.gripper else 0.0

    def _grip_call(self, fn: Any, *args: Any) -> Any:
        """A gripper exchange; a gripper socket that went silent or closed is a LinkLost, the controller's
        when RTDE is down too (a controller that died closes both; the gripper's socket often notices first)."""
        try:
            return fn(*args)
        except GripperLinkError as exc:
            link = None
            for _ in range(3):  # give ur_rtde's receive thread a moment to see the same EOF
                link = self._link_problem()
                if link is not None:
                    break
                time.sleep(0.1)
            if link is not None:
                raise self._lost(f"{exc}; {link}") from None
            msg = f"lost the link to the Robotiq gripper at {self.o.host}:63352: {exc}; the arm was stopped"
            self.stop(msg)
            raise LinkLost(msg) from None

    # -- motion -------------------------------------------------------------------------------
    def _check(self) -> None:
        if self.watchdog and self.watchdog.tripped and self.watchdog.link_lost:
            raise LinkLost(
                f"lost the link to the UR controller {self.o.host}:30004 (RTDE): {self.watchdog.tripped}; "
                "the watchdog stopped the arm"
            )
        if self.stopped and self.stopped.startswith("lost the link"):  # _lost() stopped it
            raise LinkLost(self.stopped)
        if self.stopped:
            raise RavlaError(f"the arm was stopped ({self.stopped}); reconnect to continue")
        if self.watchdog and self.watchdog.tripped:
            raise RavlaError(f"watchdog stopped the arm: {self.watchdog.tripped}")

    def servo(self, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """servoL toward a task-frame position (3,), rotation (3, 3), limited by ``safety``; returns the
        (6,) base pose sent."""
        self._check()
        cur_pos, cur_rot = self.tcp()
        current = np.concatenate([cur_pos, kin.matrix_to_rotvec(cur_rot)])
        asked = np.concatenate([np.asarray(pos, dtype=np.float64), kin.matrix_to_rotvec(np.asarray(rot))])
        safe = self.safety.limit(asked, current, self.dt)  # all limits in the task frame
        target = task_to_base(safe[:3], kin.rotvec_to_matrix(safe[3:]))
        ok = self._call(
            "servoL", self.control.servoL, list(target), 0.5, 0.5, self.dt, self.o.servo_lookahead, self.o.servo_gain
        )
        if self.watchdog:
            self.watchdog.feed()
        if not ok:
            link = self._link_problem()
            if link is not None:
                raise self._lost(f"servoL was not accepted; {link}")
            raise RavlaError(f"controller {self.o.host} refused servoL (is the control script still running?)")
        return target

    def grip(self, closed: float) -> None:
        """Command the gripper: 0 open .. 1 closed."""
        self._check()
        if self.gripper:
            self._grip_call(self.gripper.move, round(float(np.clip(closed, 0.0, 1.0)) * 255))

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
                self._call("servoStop", self.control.servoStop, 2.0, explain=False)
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
        for what, fn, args in (
            ("servoStop", self.control.servoStop, (2.0,)),
            ("stopScript", self.control.stopScript, ()),
        ):
            try:
                self._call(what, fn, *args, explain=False)
            except Exception as exc:  # the link may be gone: the next step must still be tried
                log.error("%s failed while stopping: %s", what, exc)

    def close(self) -> None:
        self.stop("closing")
        if self.watchdog:
            self.watchdog.close()
        for what, obj in (("control.disconnect", self.control), ("receive.disconnect", self.receive)):
            if obj is not None and not (self.session and self.session.lost):
                try:
                    self._call(what, obj.disconnect, timeout=1.5, explain=False)
                except Exception as exc:
                    log.warning("%s failed: %s", what, exc)
        if self.session is not None:
            self.session.close()  # the process ends (killed after 1 s if a call holds it)
        if self.gripper:
            self.gripper.close()

    def __enter__(self) -> RtdeArm:
        return self.connect()

    def __exit__(self, *exc: Any) -> None:
        self.close()
