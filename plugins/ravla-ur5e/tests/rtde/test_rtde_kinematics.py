"""The numpy DH kinematics the loopback and the backend use."""

from __future__ import annotations

import numpy as np

from ravla_ur5e import robot
from ravla_ur5e.rtde import kinematics as kin


def test_ik_inverts_fk_near_the_current_joints():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q0 = np.asarray(robot.HOME) + rng.normal(0, 0.3, 6)
        target = kin.fk(q0 + rng.normal(0, 0.05, 6))
        q, ok = kin.ik(target, q0)
        assert ok
        np.testing.assert_allclose(kin.fk(q)[:3], target[:3], atol=1e-6)
        np.testing.assert_allclose(kin.rotvec_to_matrix(kin.fk(q)[3:]), kin.rotvec_to_matrix(target[3:]), atol=1e-6)


def test_rotvec_round_trip_including_half_turns():
    for rv in ([0, 0, 0], [0.3, -0.2, 0.1], [0, np.pi, 0], [np.pi / np.sqrt(2), np.pi / np.sqrt(2), 0]):
        R = kin.rotvec_to_matrix(np.array(rv, dtype=float))
        np.testing.assert_allclose(kin.rotvec_to_matrix(kin.matrix_to_rotvec(R)), R, atol=1e-9)


def test_dh_fk_matches_the_twins_mjcf():
    from ravla_ur5e import gl

    gl.choose()  # MUJOCO_GL before mujoco is imported, for later tests that render
    from ravla_ur5e import ik

    twin = ik.TcpIK()
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = np.asarray(robot.HOME) + rng.normal(0, 0.4, 6)
        pos, rot = twin.fk(q)  # task frame, TCP at robot.TCP_OFFSET
        F = kin.fk_matrix(q)
        np.testing.assert_allclose(robot.BASE_TO_TASK @ (F[:3, 3] + F[:3, 2] * robot.TCP_OFFSET), pos, atol=1e-6)
        np.testing.assert_allclose(robot.BASE_TO_TASK @ F[:3, :3], rot, atol=1e-6)
