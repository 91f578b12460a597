"""Differential IK for the TCP with mink, on an arm-only copy of the model.

The scene model also holds free objects, drawers and pedals; solving on the arm alone keeps the
problem 6-D and independent of the task. A few damped QP steps per 10 Hz control step are enough
because a control step moves the TCP by a few centimetres at most.
"""

from __future__ import annotations

import logging

import numpy as np

from ravla_ur5e import gl, robot

gl.choose()  # before mink imports mujoco (a no-op once chosen)

import mink  # noqa: E402
import mujoco  # noqa: E402

log = logging.getLogger(__name__)


class TcpIK:
    """Joint angles (6,) that put the ``tcp`` site at a target position (3,) and rotation (3, 3)."""

    def __init__(self, iterations: int = 4, tolerance: float = 1e-4):
        self.model = mujoco.MjModel.from_xml_string(robot.arm_only_xml())
        self.config = mink.Configuration(self.model)
        self.task = mink.FrameTask("tcp", "site", position_cost=1.0, orientation_cost=0.3, lm_damping=1e-3)
        # a weak pull toward the home posture picks one of the redundant-ish wrist solutions
        self.posture = mink.PostureTask(self.model, cost=1e-3)
        self.posture.set_target(np.asarray(robot.HOME))
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.iterations = iterations
        self.tolerance = tolerance

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and rotation (3, 3) at joint angles ``q`` (6,)."""
        self.config.update(np.asarray(q, dtype=float))
        T = self.config.get_transform_frame_to_world("tcp", "site")
        return T.translation().copy(), T.rotation().as_matrix().copy()

    def solve(self, q: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Joint angles (6,) near ``q`` (6,) reaching ``pos`` (3,), ``rot`` (3, 3) as well as possible."""
        self.config.update(np.asarray(q, dtype=float))
        target = mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), pos)
        self.task.set_target(target)
        dt = 1.0  # the QP returns a joint step; dt only scales it
        for _ in range(self.iterations):
            vel = mink.solve_ik(self.config, [self.task, self.posture], dt, "daqp", damping=1e-4, limits=self.limits)
            self.config.integrate_inplace(vel, dt)
            err = self.task.compute_error(self.config)
            if np.linalg.norm(err[:3]) < self.tolerance and np.linalg.norm(err[3:]) < 10 * self.tolerance:
                break
        return self.config.q.copy()
