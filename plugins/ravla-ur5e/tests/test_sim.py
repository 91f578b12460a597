"""Physics, IK, gripper, cameras and seeds of the twin."""

import numpy as np
import pytest

from ravla.data.scripted import rollout
from ravla_ur5e.rotation import mat_to_rotvec


def test_same_seed_same_episode_other_seed_other_scene(emb):
    runs = []
    for seed in (5, 5, 6):
        env = emb.make_env("throw-trash", seed)
        try:
            runs.append(rollout(env, emb.expert(env))[0])
        finally:
            env.close()
    a, b, c = runs
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["image.agentview"][0], c["image.agentview"][0])


def test_ik_reaches_commanded_deltas(emb):
    env = emb.make_env("lift-block", 0, render=False)
    try:
        env.reset()
        for _ in range(3):  # settle after reset
            env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        for delta in ([0.02, 0, 0], [0, -0.03, 0], [0, 0, 0.025], [-0.01, 0.01, -0.01]):
            p0, _ = env.tcp_pose()
            env.step(np.r_[delta, 0, 0, 0, -1.0])
            env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))  # the servos finish the move
            moved = env.tcp_pose()[0] - p0
            np.testing.assert_allclose(moved, delta, atol=0.003)
        _, r0 = env.tcp_pose()
        env.step(np.array([0, 0, 0, 0, 0, 0.15, -1.0]))
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        turned = mat_to_rotvec(env.tcp_pose()[1] @ r0.T)
        np.testing.assert_allclose(turned, [0, 0, 0.15], atol=0.02)
    finally:
        env.close()


def test_gripper_holds_a_block_while_lifting_and_waiting(emb):
    env = emb.make_env("lift-block", 1, render=False)
    try:
        _, ok = rollout(env, emb.expert(env))
        assert ok and env.held("block")
        z0 = env.body_pos("block")[2]
        for _ in range(5):  # carry it up further, then wait
            env.step(np.array([0, 0, 0.02, 0, 0, 0, 1.0]))
        for _ in range(10):
            env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
        assert env.held("block") and env.body_pos("block")[2] > z0 + 0.08
        assert 0.045 < env.gripper_width() < 0.052  # the 50 mm block between the pads
        for _ in range(8):  # opening drops it
            env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        assert env.body_pos("block")[2] < 0.04
    finally:
        env.close()


@pytest.mark.parametrize("camera", ["agentview", "wrist"])
def test_cameras_see_the_task_objects(emb, camera):
    """Pixels change where the object is: render, move the object out of the scene, render again."""
    env = emb.make_env("stack-box", 2)
    try:
        env.reset()
        img = env.render(camera)
        assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20
        d = env.data
        adr = env.model.joint("large_box").qposadr[0]
        d.qpos[adr : adr + 3] = [5.0, 5.0, -5.0]
        import mujoco

        mujoco.mj_forward(env.model, d)
        gone = env.render(camera)
        changed = np.abs(img.astype(int) - gone.astype(int)).sum(-1) > 30
        assert changed.sum() > 20, f"{camera}: the large box covers only {changed.sum()} pixels"
    finally:
        env.close()


def test_the_red_bin_is_red_in_the_third_person_view(emb):
    env = emb.make_env("throw-trash", 0)
    try:
        img = env.reset()["images"]["agentview"].astype(int)
        red = (img[..., 0] > 150) & (img[..., 1] < 70) & (img[..., 2] < 70)
        assert red.sum() > 30
    finally:
        env.close()


@pytest.mark.parametrize("half", [0.015, 0.0375])  # 3 cm and 7.5 cm cubes, 0.2 kg
def test_gripper_lifts_3_to_8_cm_objects(half):
    from ravla.embodiment import TaskInfo
    from ravla_ur5e.env import SimEnv
    from ravla_ur5e.expert import PhaseExpert, box_yaw, pick
    from ravla_ur5e.tasks import TaskDef

    def build(scene, rng):
        scene.box("cube", (0.45, 0.05), (half, half, half), "red", yaw=0.3, mass=0.2)
        return {}

    lifted = lambda env: env.held("cube") and env.body_pos("cube")[2] > half + 0.1  # noqa: E731
    task = TaskDef(
        TaskInfo("lift-test", "lift the cube", 200),
        build,
        lifted,
        lifted,
        lambda env: pick("cube", max(half, 0.018), lambda env: box_yaw(env, "cube"), clear=0.15),
    )
    env = SimEnv(task, 0, image_size=32, cameras=(), render=False)
    _, ok = rollout(env, PhaseExpert(env, task.plan(env)))
    assert ok
    for _ in range(10):  # and it stays in the hand
        env.step(np.array([0.0, 0.02, 0, 0, 0, 0, 1.0]))
    assert env.held("cube") and abs(env.gripper_width() - 2 * half) < 0.006
