"""Scripted experts: a list of phases, each a TCP target computed from privileged state.

An expert sends the same 7-D end-effector-delta action a policy sends (``ravla_ur5e.env``): it
moves the TCP toward the current phase's target, turns the tool toward ``Rz(yaw) @ TOOL_DOWN``,
and sets the gripper. A phase ends when the target is reached (and, if it says so, after ``hold``
further steps), when its ``until`` predicate holds, or after ``max_steps`` (so a stuck phase
cannot stall the episode; the predicates then judge the result). Targets are re-evaluated every
step from the live object poses, so the expert corrects for an object that slid or rotated.

The pace is a person's driving the arm with a spacemouse, as in the paper's teleoperated
demonstrations (typically 128 steps at 10 Hz, appendix B): about 8 cm/s in free space
(``TRANSIT``), 6 cm/s toward a contact (``NEAR``, slowing down before it), 2 cm/s in contact
(``CONTACT``), a short hold at grasp and release. The TCP velocity changes by at most ``ACCEL``
per step and slows down before a target (``v <= sqrt(2 ACCEL d)``): no jumps between phases.
The action space still allows 5 cm per step; only the expert is slow.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ravla_ur5e import robot
from ravla_ur5e.env import SimEnv
from ravla_ur5e.rotation import mat_to_rotvec, yaw_mat

log = logging.getLogger(__name__)

TRANSIT_Z = 0.22  # m, height of a carried object's centre while it moves between places
# teleoperation pace, m per 10 Hz step (see the module docstring)
TRANSIT = 0.008  # free space: 8 cm/s
LIFT = 0.006  # lifting a grasped object, backing off
NEAR = 0.006  # toward a contact: descend to a grasp, lower onto a goal (slowing to ~3 mm at the end)
CONTACT = 0.002  # pushing, pressing, pulling
STILL = 0.001  # while the fingers close: the hand waits
ACCEL = 0.0015  # m per step per step: 0 to TRANSIT in about half a second
ROT_SPEED = 0.06  # rad per step (about 35 degrees/s)
GRASP_HOLD = 5  # steps the fingers stay closed on an object before it is lifted
RELEASE_HOLD = 4  # steps the fingers stay open before the hand moves away
Target = Callable[[SimEnv], tuple[np.ndarray, float]]  # → TCP position (3,), tool yaw (rad)


@dataclass
class Phase:
    name: str
    target: Target
    grip: float  # -1 open ... +1 closed
    speed: float = TRANSIT  # m per step, the top speed of this phase
    tol: float = 0.008  # m
    hold: int = 0  # steps to keep sending this phase after reaching its target
    until: Callable[[SimEnv], bool] | None = None  # ends the phase early when true
    max_steps: int = 150
    abort: Callable[[SimEnv], bool] | None = None  # when true, start the plan again (e.g. grasp lost)


class PhaseExpert:
    """Runs ``phases`` in order on ``env``; after the last one it holds still."""

    def __init__(self, env: SimEnv, phases: Sequence[Phase], retries: int = 2):
        self.env = env
        self.phases = list(phases)
        self.retries = retries
        self.index = 0
        self._steps_in_phase = 0
        self._held = 0
        self._velocity = np.zeros(3)  # the last commanded TCP translation, m per step

    @property
    def done(self) -> bool:
        return self.index >= len(self.phases)

    @property
    def phase(self) -> str:
        return self.phases[self.index].name if not self.done else "done"

    def act(self, obs: dict[str, Any]) -> np.ndarray:  # obs unused: the expert reads privileged state
        env = self.env
        while not self.done:
            ph = self.phases[self.index]
            if ph.abort is not None and self.retries > 0 and ph.abort(env):
                log.debug("phase %s aborted; starting again", ph.name)
                self.retries -= 1
                self.index, self._steps_in_phase, self._held = 0, 0, 0
                continue
            pos, yaw = ph.target(env)
            tcp, rot = env.tcp_pose()
            err = pos - tcp
            rot_err = mat_to_rotvec(yaw_mat(yaw) @ robot.TOOL_DOWN @ rot.T)
            reached = np.linalg.norm(err) < ph.tol and np.linalg.norm(rot_err) < 0.08
            if reached:
                self._held += 1
            finished = (
                (reached and self._held > ph.hold)
                or (ph.until is not None and ph.until(env))
                or self._steps_in_phase >= ph.max_steps
            )
            if not finished:
                break
            if self._steps_in_phase >= ph.max_steps and not reached:
                log.debug("phase %s timed out (error %.3f m)", ph.name, float(np.linalg.norm(err)))
            self.index += 1
            self._steps_in_phase = 0
            self._held = 0
        if self.done:
            grip = self.phases[-1].grip if self.phases else -1.0
            self._velocity = np.zeros(3)
            return np.array([0, 0, 0, 0, 0, 0, grip], dtype=np.float32)
        self._steps_in_phase += 1
        dpos = self._translation(err, ph.speed)
        r = float(np.linalg.norm(rot_err))
        drot = rot_err * min(1.0, ROT_SPEED / r) if r > 1e-9 else np.zeros(3)
        return np.concatenate([dpos, drot, [ph.grip]]).astype(np.float32)

    def _translation(self, err: np.ndarray, speed: float) -> np.ndarray:
        """This step's TCP translation (3,) toward ``err``: at most ``speed``, slowing to stop at the
        target, and within ``ACCEL`` of the last step's translation."""
        n = float(np.linalg.norm(err))
        want = err * (min(speed, np.sqrt(2 * ACCEL * n), n) / n) if n > 1e-9 else np.zeros(3)
        change = want - self._velocity
        c = float(np.linalg.norm(change))
        if c > ACCEL:
            change *= ACCEL / c
        self._velocity = self._velocity + change
        return self._velocity


# -- targets ------------------------------------------------------------------------------------
def box_yaw(env: SimEnv, body: str) -> float:
    """The tool yaw in [-pi/4, pi/4] that puts the fingers square to a box's faces."""
    y = env.body_yaw(body)
    return float((y + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def at(fn: Callable[[SimEnv], np.ndarray], yaw: float | Callable[[SimEnv], float] = 0.0) -> Target:
    """A target at position ``fn(env)`` with a fixed or computed yaw."""
    return lambda env: (np.asarray(fn(env), dtype=float), yaw(env) if callable(yaw) else yaw)


def carrying(body: str, goal: Callable[[SimEnv], np.ndarray], yaw: Callable[[SimEnv], float]) -> Target:
    """Where the TCP must go so that the held ``body``'s centre reaches ``goal(env)``."""

    def target(env: SimEnv) -> tuple[np.ndarray, float]:
        offset = env.tcp_pose()[0] - env.body_pos(body)
        return np.asarray(goal(env)) + offset, yaw(env)

    return target


def current_yaw(env: SimEnv) -> float:
    rot = env.tcp_pose()[1] @ robot.TOOL_DOWN.T
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def pick(body: str, grasp_z: float, yaw: Callable[[SimEnv], float], clear: float = 0.12) -> list[Phase]:
    """Open above ``body``, descend to ``grasp_z`` (TCP height), close, lift by ``clear``."""
    above = lambda env: env.body_pos(body) * [1, 1, 0] + [0, 0, grasp_z + clear]  # noqa: E731
    down = lambda env: env.body_pos(body) * [1, 1, 0] + [0, 0, grasp_z]  # noqa: E731
    return [
        Phase("approach", at(above, yaw), -1.0, speed=TRANSIT, tol=0.015),
        Phase("descend", at(down, yaw), -1.0, speed=NEAR, tol=0.004, max_steps=80),
        Phase("close", at(down, yaw), 1.0, speed=STILL, tol=0.05, hold=GRASP_HOLD, max_steps=15),
        Phase(
            "lift",
            at(lambda env: down(env) + [0, 0, clear], current_yaw),
            1.0,
            speed=LIFT,
            tol=0.015,
            max_steps=80,
            abort=lambda env: not env.held(body),
        ),
    ]


def place(
    body: str, goal: Callable[[SimEnv], np.ndarray], carry_z: float = 0.12, retreat: float = 0.1, lower: float = 0.0
) -> list[Phase]:
    """Carry the held ``body`` above ``goal`` (its centre at ``carry_z`` above the goal), lower
    it to ``goal + lower`` (``lower`` > 0 drops it from that height), open, and move up."""
    # carried high enough to pass over every fixture (cabinet handles stand 0.16 m tall)
    high = lambda env: np.asarray(goal(env)) * [1, 1, 0] + [0, 0, max(float(goal(env)[2]) + carry_z, TRANSIT_Z)]  # noqa: E731
    low = lambda env: np.asarray(goal(env)) + [0, 0, lower]  # noqa: E731
    up = lambda env: env.tcp_pose()[0] * [1, 1, 0] + [0, 0, float(goal(env)[2]) + carry_z + retreat]  # noqa: E731
    lost = lambda env: not env.held(body)  # noqa: E731
    return [
        Phase("carry", carrying(body, high, current_yaw), 1.0, speed=TRANSIT, tol=0.015, abort=lost),
        Phase("lower", carrying(body, low, current_yaw), 1.0, speed=NEAR, tol=0.006, max_steps=80, abort=lost),
        Phase("release", lambda env: (env.tcp_pose()[0], current_yaw(env)), -1.0, tol=1.0, hold=RELEASE_HOLD),
        Phase("retreat", at(lambda env: up(env), current_yaw), -1.0, speed=LIFT, tol=0.03, max_steps=40),
    ]
