"""Axis-angle (rotation vector) to and from rotation matrices, through MuJoCo's own routines."""

from __future__ import annotations

import numpy as np

from ravla_ur5e import gl

gl.choose()  # before mujoco is imported (a no-op once chosen)

import mujoco  # noqa: E402


def rotvec_to_mat(v: np.ndarray) -> np.ndarray:
    """(3,) axis-angle, rad → (3, 3)."""
    v = np.asarray(v, dtype=float)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, v / angle, angle)
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, q)
    return m.reshape(3, 3)


def mat_to_rotvec(m: np.ndarray) -> np.ndarray:
    """(3, 3) → (3,) axis-angle with angle in [0, pi]."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(m, dtype=float).reshape(9))
    if q[0] < 0:
        q = -q
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def yaw_mat(yaw: float) -> np.ndarray:
    """(3, 3) rotation about z by ``yaw`` rad."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
