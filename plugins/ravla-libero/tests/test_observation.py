"""Rendered observations: right side up (the table fills the lower half of agentview), not constant."""

import os

import mujoco
import numpy as np
import pytest

from ravla.embodiment import SEED_BASE
from ravla_libero.embodiment import Libero
from ravla_libero.observation import quat_to_axis_angle

SIZE = 64


@pytest.fixture(scope="module")
def rendered():
    emb = Libero(Libero.Options(image_size=SIZE, keep_envs=0))
    env = emb.make_env("libero_goal.put_the_bowl_on_the_plate", SEED_BASE["eval"])
    obs = env.reset()
    yield env, obs
    env.close()


@pytest.mark.slow
def test_images_right_side_up_and_not_constant(rendered):
    env, obs = rendered
    img, wrist = obs["images"]["agentview"], obs["images"]["wrist"]
    assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8 and wrist.shape == (SIZE, SIZE, 3)
    assert img.std() > 10 and wrist.std() > 10
    # Reference: MuJoCo's own renderer returns rows top first; its segmentation marks the table.
    m, d = env.robosuite_env.sim.model._model, env.robosuite_env.sim.data._data
    with mujoco.Renderer(m, SIZE, SIZE) as r:
        r.update_scene(d, camera="agentview")
        ref = r.render().astype(float)
        r.enable_segmentation_rendering()
        r.update_scene(d, camera="agentview")
        seg = r.render()
    table = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("table_collision", "table_visual")}
    mask = np.isin(seg[..., 0], list(table)) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    rows = np.nonzero(mask)[0]
    assert rows.size > 0.1 * SIZE * SIZE
    assert np.mean(rows >= SIZE // 2) > 0.75  # the table is in the lower half

    def dist(a):
        return float(np.abs(a.astype(float) - ref).mean())

    # MuJoCo's reference is the raw camera view; ours is it rotated 180° from robosuite's upside-down
    # frame, i.e. the reference mirrored left-right: rows match, not the upside-down raw frame.
    assert dist(img[:, ::-1]) < 0.5 * dist(img[::-1, ::-1])
    assert dist(img[:, ::-1]) < 0.5 * dist(img[::-1])


@pytest.mark.slow
def test_images_change_when_the_robot_moves(rendered):
    env, obs = rendered
    before = obs["images"]["wrist"].astype(int)
    for _ in range(5):
        obs = env.step(np.array([0, 0, 1.0, 0, 0, 0, -1]))
    assert np.abs(obs["images"]["wrist"].astype(int) - before).mean() > 2


def test_axis_angle_matches_robosuite():
    from robosuite.utils.transform_utils import quat2axisangle

    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(quat_to_axis_angle(q), quat2axisangle(q.copy()), atol=1e-9)


@pytest.mark.slow
def test_offscreen_buffer_single_sampled_unless_asked(rendered):
    env, obs = rendered
    assert env.robosuite_env.sim._render_context_offscreen.con.offSamples == 0
    emb = Libero(Libero.Options(image_size=SIZE, keep_envs=0, multisampling=True))
    msaa = emb.make_env("libero_goal.put_the_bowl_on_the_plate", SEED_BASE["eval"])
    try:
        obs_msaa = msaa.reset()
        assert msaa.robosuite_env.sim._render_context_offscreen.con.offSamples > 0
        # the same scene, only edges anti-aliased
        diff = np.abs(obs_msaa["images"]["agentview"].astype(float) - obs["images"]["agentview"].astype(float))
        assert diff.mean() < 12
    finally:
        msaa.close()


@pytest.mark.slow
def test_a_black_render_stops_the_rollout_with_the_task_and_camera(rendered):
    from ravla_libero.env import _blank

    env, _ = rendered
    sim = env.robosuite_env.sim
    sim.render = _blank  # every camera comes back black, as after the lost framebuffers
    try:
        with pytest.raises(RuntimeError, match="camera agentview rendered a black frame") as e:
            env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        assert "libero_goal.put_the_bowl_on_the_plate" in str(e.value)
    finally:
        del sim.render
    obs = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))  # rendering again: accepted
    assert obs["images"]["agentview"].mean() > 20


@pytest.mark.slow
def test_blind_steps_render_nothing_and_change_nothing_else():
    emb = Libero(Libero.Options(image_size=SIZE, keep_envs=0))
    task, seed = "libero_goal.put_the_bowl_on_the_plate", SEED_BASE["eval"] + 1
    a, b = emb.make_env(task, seed), emb.make_env(task, seed)
    try:
        a.reset(), b.reset()
        act = np.array([0.3, -0.2, 0.4, 0, 0, 0.1, -1.0])
        renders = {"n": 0}
        ctx = b.robosuite_env.sim._render_context_offscreen
        real_render = ctx.render

        def counting(*args, **kwargs):
            renders["n"] += 1
            return real_render(*args, **kwargs)

        ctx.render = counting
        for _ in range(7):
            obs_a = a.step(act)
            b.step_blind(act)
        assert renders["n"] == 0
        obs_a, obs_b = a.step(act), b.step(act)
        assert renders["n"] == 2  # both cameras, on the observed step only
        np.testing.assert_allclose(obs_b["state"], obs_a["state"], atol=1e-9)
        for cam in ("agentview", "wrist"):
            assert np.array_equal(obs_b["images"][cam], obs_a["images"][cam])
    finally:
        a.close(), b.close()


@pytest.mark.slow
def test_a_process_with_live_rendering_envs_exits_without_gl_tracebacks():
    import subprocess
    import sys

    code = (
        "from ravla.embodiment import SEED_BASE\n"
        "from ravla_libero.embodiment import Libero\n"
        "emb = Libero(Libero.Options(image_size=32, keep_envs=2))\n"
        "a = emb.make_env('libero_goal.put_the_bowl_on_the_plate', SEED_BASE['eval']); a.reset(); a.close()\n"
        "b = emb.make_env('libero_goal.put_the_bowl_on_the_plate', SEED_BASE['eval'] + 1); b.reset()\n"
        "print('stepped', b.step(b.raw and __import__('numpy').zeros(7))['images']['agentview'].shape)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "stepped (32, 32, 3)" in out.stdout
    assert "Traceback" not in out.stderr and "EGLError" not in out.stderr, out.stderr[-2000:]


@pytest.mark.slow
def test_exit_hook_frees_the_gl_context_of_every_live_rendering_env():
    from ravla_libero import env as env_mod

    emb = Libero(Libero.Options(image_size=32, keep_envs=1))
    e = emb.make_env("libero_goal.put_the_bowl_on_the_plate", SEED_BASE["eval"])
    e.reset()
    gl = e.robosuite_env.sim._render_context_offscreen.gl_ctx
    assert gl._context
    env_mod._free_all_gl()
    assert not gl._context  # freed while the display is still up; robosuite's __del__ then does nothing
