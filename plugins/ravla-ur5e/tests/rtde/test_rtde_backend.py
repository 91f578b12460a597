"""The rtde backend against the loopback controller, through the real ur_rtde 1.6 client."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from ravla.embodiment import TaskInfo
from ravla.errors import RavlaError
from ravla_ur5e import robot
from ravla_ur5e.rtde import kinematics as kin
from ravla_ur5e.rtde.arm import ArmOptions, RtdeArm
from ravla_ur5e.rtde.env import RtdeEnv

pytestmark = pytest.mark.timeout(60)

TASK = TaskInfo(id="stack-box", instruction="stack the box", max_steps=10)


def options(host: str, **kw) -> ArmOptions:
    # 125 Hz RTDE (the CB3 rate) keeps two cores free for the rest of the suite
    return ArmOptions(host=host, rtde_hz=125.0, **kw)


def test_connect_reads_state_of_the_arm(controller):
    with RtdeArm(options(controller.host)) as arm:
        pos, rot = arm.tcp()
        # the loopback starts at the twin's home; setTcp put the TCP at the grasp point
        F = kin.fk_matrix(robot.HOME)
        want = robot.BASE_TO_TASK @ (F[:3, 3] + F[:3, 2] * robot.TCP_OFFSET)
        np.testing.assert_allclose(pos, want, atol=1e-6)
        np.testing.assert_allclose(rot, robot.TOOL_DOWN, atol=1e-2)  # home points the tool down
        np.testing.assert_allclose(arm.joints(), robot.HOME, atol=1e-6)
        assert arm.runtime_state() == 2  # the uploaded control script is PLAYING
        assert arm.info["controller"][0] == 5
    names = controller.names()
    assert names[:2] == ["script", "setTcp"]
    assert names[-2:] == ["stopScript", "program_stopped"]  # close() stops the arm


def test_servol_steps_reach_their_target(controller):
    with RtdeArm(options(controller.host)) as arm:
        env = RtdeEnv(TASK, arm, cameras=("wrist",), image_size=(8, 8), move_home=False)
        obs = env.reset()
        start = obs["state"][6:9].astype(np.float64)
        t0 = time.monotonic()
        for _ in range(5):
            obs = env.step(np.array([0.0, 0.015, 0.015, 0.0, 0.0, 0.0, -1.0]))  # 0.21 m/s
        took = time.monotonic() - t0
        time.sleep(0.3)  # servoL's last target is reached after its 0.1 s interpolation
        pos, _ = arm.tcp()
        np.testing.assert_allclose(pos - start, [0.0, 0.075, 0.075], atol=2e-3)
        # 5 steps at 10 Hz: never faster; the ceiling is generous, a loaded CI machine is slow, not wrong
        assert 0.45 <= took < 5.0
        assert obs["images"]["wrist"].shape == (8, 8, 3) and obs["state"].shape == (13,)
        assert arm.safety.clips == []


def test_workspace_violation_is_clipped_and_logged(controller, caplog):
    caplog.set_level(logging.WARNING, logger="ravla_ur5e.rtde.safety")
    with RtdeArm(options(controller.host)) as arm:
        top = float(arm.tcp()[0][2]) + 0.03  # 3 cm above the home TCP
        arm.safety.workspace_hi = np.array([0.8, 0.4, top])
        env = RtdeEnv(TASK, arm, move_home=False)
        env.reset()
        for _ in range(4):
            env.step(np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0, -1.0]))  # asks for +20 cm
        time.sleep(0.3)
        pos, _ = arm.tcp()
        assert pos[2] == pytest.approx(top, abs=2e-3)
        kinds = [c.kind for c in arm.safety.clips]
        assert "workspace" in kinds
        # 5 cm per 0.1 s is 0.5 m/s, over the 0.25 m/s limit
        assert "linear_speed" in kinds
        assert all(c.sent[2] <= top + 1e-6 for c in arm.safety.clips if c.kind == "workspace")
    assert sum("safety clip (workspace)" in r.message for r in caplog.records) == kinds.count("workspace")


def test_watchdog_stops_the_arm_when_the_policy_stalls(controller):
    with RtdeArm(options(controller.host, action_deadline=0.3)) as arm:
        pos, rot = arm.tcp()
        for i in range(3):
            arm.servo(pos + [0.0, 0.0, 0.01 * (i + 1)], rot)
            time.sleep(0.1)
        time.sleep(0.8)  # the policy stalls
        assert arm.watchdog.tripped and arm.watchdog.tripped.startswith("no fresh action")
        assert arm.runtime_state() == 1  # stopScript ended the program
        held = arm.tcp()[0]
        with pytest.raises(RavlaError, match="stopped"):
            arm.servo(pos + [0.0, 0.0, 0.1], rot)
        time.sleep(0.2)
        np.testing.assert_allclose(arm.tcp()[0], held, atol=1e-6)
    names = controller.names()
    i = names.index("servoStop")
    assert names[i + 1] == "stopScript"


def test_watchdog_stops_when_the_controller_dies_mid_loop(make_controller):
    c = make_controller()
    arm = RtdeArm(options(c.host, action_deadline=5.0))  # staleness cannot be what trips it
    arm.connect()
    try:
        pos, rot = arm.tcp()
        killed_at = None
        for i in range(30):
            if i == 5:
                c.kill()
                killed_at = time.monotonic()
            if arm.watchdog.tripped:
                break
            try:
                arm.servo(pos + [0.0, 0.0, 0.005 * i], rot)
            except RavlaError:
                pass  # a read from the dead controller may fail or time out: the loop goes on
            time.sleep(0.1)
        assert arm.watchdog.tripped and "link dropped" in arm.watchdog.tripped
        assert arm.stopped == arm.watchdog.tripped
        with pytest.raises(RavlaError):
            arm.servo(pos, rot)
        assert time.monotonic() - killed_at < 10.0  # bounded (ceilings generous: CI machines are loaded)
    finally:
        t0 = time.monotonic()
        arm.close()
        assert time.monotonic() - t0 < 20.0  # every call on the way out is bounded


@pytest.mark.parametrize("silent, port", [(("--silent",), "29999"), (("--silent-port", "30004"), "30004")])
def test_silent_controller_fails_with_a_clear_error(make_controller, silent, port):
    c = make_controller(*silent)
    t0 = time.monotonic()
    with pytest.raises(RavlaError, match=f"{c.host}:{port}.*did not answer"):
        RtdeArm(options(c.host, connect_timeout=1.0)).connect()
    assert time.monotonic() - t0 < 15.0  # bounded, where ur_rtde alone blocks forever


def test_nothing_listening_is_a_clear_error():
    t0 = time.monotonic()
    with pytest.raises(RavlaError, match="cannot reach UR controller 127.0.0.1:29999"):
        RtdeArm(options("127.0.0.1", connect_timeout=1.0)).connect()
    assert time.monotonic() - t0 < 10.0


def test_gripper_opens_and_closes_over_its_socket(controller):
    with RtdeArm(options(controller.host)) as arm:
        assert arm.gripper_opening() == 0.0
        arm.grip(1.0)
        time.sleep(0.8)  # the 2F-85 closes in about 0.6 s at full speed
        assert arm.gripper_opening() == pytest.approx(1.0, abs=0.01)
        arm.grip(0.5)
        time.sleep(0.5)
        assert arm.gripper_opening() == pytest.approx(0.5, abs=0.01)
    g = [e for e in controller.events() if e["event"] == "gripper"]
    assert g[0]["ACT"] == 1 and g[-1]["PRE"] == 128
