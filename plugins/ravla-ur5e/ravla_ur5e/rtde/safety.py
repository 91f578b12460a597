"""Limits the backend enforces on every commanded TCP pose, whatever the policy says.

A target is first limited in speed (its step from the current pose over one control period),
then clipped into the workspace box. Every clip is logged with what was asked and what was sent,
and kept in ``Safety.clips`` so a run's record can carry them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ravla_ur5e.rtde import kinematics as kin

log = logging.getLogger(__name__)


@dataclass
class Clip:
    step: int
    kind: str  # "workspace" | "linear_speed" | "angular_speed" | "non_finite"
    asked: list[float]
    sent: list[float]


@dataclass
class Safety:
    workspace_lo: np.ndarray  # (3,) m, in the frame of the poses given to limit()
    workspace_hi: np.ndarray  # (3,) m
    max_linear_speed: float  # m/s at the TCP
    max_angular_speed: float  # rad/s
    clips: list[Clip] = field(default_factory=list)
    step: int = 0

    def limit(self, target: np.ndarray, current: np.ndarray, dt: float) -> np.ndarray:
        """(6,) target pose -> (6,) pose that is safe to send from (6,) ``current`` over ``dt`` s."""
        self.step += 1
        target = np.asarray(target, dtype=np.float64).copy()
        if not np.isfinite(target).all():
            self._clip("non_finite", target, current)
            return np.asarray(current, dtype=np.float64).copy()
        asked = target.copy()
        # linear speed
        d = target[:3] - current[:3]
        n, cap = float(np.linalg.norm(d)), self.max_linear_speed * dt
        if n > cap:
            target[:3] = current[:3] + d * (cap / n)
            self._clip("linear_speed", asked, target)
        # angular speed: scale the relative rotation's angle
        R_cur = kin.rotvec_to_matrix(current[3:])
        rel = kin.matrix_to_rotvec(kin.rotvec_to_matrix(target[3:]) @ R_cur.T)
        ang, cap = float(np.linalg.norm(rel)), self.max_angular_speed * dt
        if ang > cap:
            rel *= cap / ang
            target[3:] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(rel) @ R_cur)
            self._clip("angular_speed", asked, target)
        # workspace box
        boxed = np.clip(target[:3], self.workspace_lo, self.workspace_hi)
        if not np.allclose(boxed, target[:3]):
            before = target.copy()
            target[:3] = boxed
            self._clip("workspace", before, target)
        return target

    def _clip(self, kind: str, asked: np.ndarray, sent: np.ndarray) -> None:
        c = Clip(self.step, kind, [round(float(v), 5) for v in asked], [round(float(v), 5) for v in sent])
        self.clips.append(c)
        log.warning("safety clip (%s) at step %d: asked %s, sent %s", kind, c.step, c.asked, c.sent)
