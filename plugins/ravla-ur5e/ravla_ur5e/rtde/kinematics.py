"""UR5e forward and inverse kinematics in numpy, from the published DH parameters.

Poses are UR's: ``[x, y, z, rx, ry, rz]`` in metres and an axis-angle rotation vector (radians),
the TCP at the tool flange (no TCP offset). Joint vectors are (6,) radians, base to wrist 3.

The loopback controller moves its arm with these, and the rtde backend uses them to keep a
commanded pose reachable; the MuJoCo twin has its own model (mink), from the same numbers.
"""

from __future__ import annotations

import numpy as np

# Universal Robots, "DH parameters for calculations of kinematics and dynamics", UR5e.
D = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])  # (6,) m
A = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])  # (6,) m
ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])  # (6,) rad


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rodrigues: (3,) axis-angle -> (3, 3) rotation."""
    rv = np.asarray(rv, dtype=np.float64)
    theta = float(np.linalg.norm(rv))
    if theta < 1e-12:
        return np.eye(3)
    k = rv / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) axis-angle, angle in [0, pi]."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos))
    if theta < 1e-9:
        return np.zeros(3)
    if np.pi - theta < 1e-6:
        # near pi the antisymmetric part vanishes: take the axis from the symmetric part
        M = (R + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diag(M), 0.0, None))
        i = int(np.argmax(axis))
        axis = M[i] / axis[i]
        return axis / np.linalg.norm(axis) * theta
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w / (2.0 * np.sin(theta)) * theta


def _frames(q: np.ndarray) -> list[np.ndarray]:
    """Base-to-joint transforms T_0, T_1, ..., T_6 (each (4, 4)); T_6 is the flange."""
    T = np.eye(4)
    out = [T]
    for i in range(6):
        ct, st = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(ALPHA[i]), np.sin(ALPHA[i])
        Ti = np.array(
            [
                [ct, -st * ca, st * sa, A[i] * ct],
                [st, ct * ca, -ct * sa, A[i] * st],
                [0.0, sa, ca, D[i]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        T = T @ Ti
        out.append(T)
    return out


def fk_matrix(q: np.ndarray) -> np.ndarray:
    """(6,) joints -> (4, 4) flange transform in the base frame."""
    return _frames(np.asarray(q, dtype=np.float64))[-1]


def fk(q: np.ndarray) -> np.ndarray:
    """(6,) joints -> (6,) pose [x, y, z, rx, ry, rz]."""
    T = fk_matrix(q)
    return np.concatenate([T[:3, 3], matrix_to_rotvec(T[:3, :3])])


def jacobian(q: np.ndarray) -> np.ndarray:
    """(6,) joints -> (6, 6) geometric Jacobian [linear; angular] in the base frame."""
    frames = _frames(np.asarray(q, dtype=np.float64))
    p_e = frames[-1][:3, 3]
    J = np.zeros((6, 6))
    for i in range(6):
        z, p = frames[i][:3, 2], frames[i][:3, 3]
        J[:3, i] = np.cross(z, p_e - p)
        J[3:, i] = z
    return J


def pose_error(target: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(6,) [position error; rotation-vector error] from transform ``T`` to pose ``target``."""
    R_t = rotvec_to_matrix(target[3:])
    return np.concatenate([target[:3] - T[:3, 3], matrix_to_rotvec(R_t @ T[:3, :3].T)])


def ik(
    target: np.ndarray, q_near: np.ndarray, *, iters: int = 100, tol: float = 1e-6, damping: float = 1e-3
) -> tuple[np.ndarray, bool]:
    """Damped least squares from ``q_near``: (6,) pose -> ((6,) joints, converged).

    Starting from the current joints keeps the solution on the arm's current branch, as the
    controller's ``get_inverse_kin(pose, qnear)`` does.
    """
    target = np.asarray(target, dtype=np.float64)
    q = np.asarray(q_near, dtype=np.float64).copy()
    for _ in range(iters):
        err = pose_error(target, fk_matrix(q))
        if float(np.linalg.norm(err)) < tol:
            return q, True
        J = jacobian(q)
        step = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), err)
        # bound one step so a far target does not throw the arm across a singularity
        n = float(np.linalg.norm(step))
        if n > 0.5:
            step *= 0.5 / n
        q += step
    return q, float(np.linalg.norm(pose_error(target, fk_matrix(q)))) < 1e-4
