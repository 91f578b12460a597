"""Every task of the four suites loads, resets to an upstream init state and steps, offline."""

import numpy as np
import pytest

from ravla.embodiment import SEED_BASE
from ravla_libero.embodiment import Libero
from ravla_libero.suites import init_states

EVAL = SEED_BASE["eval"]


@pytest.mark.slow
def test_all_forty_tasks_load_reset_and_step():
    emb = Libero(Libero.Options(render=False, settle_steps=0, keep_envs=0))
    assert len(emb.tasks()) == 40
    for tid, t in emb.libero_tasks().items():
        env = emb.make_env(tid, EVAL + 3)
        obs = env.reset()
        expected = init_states(t.init_states)[3]
        sim = env.robosuite_env.sim
        np.testing.assert_allclose(sim.get_state().flatten()[1:], expected[1:], atol=1e-6, err_msg=tid)
        assert obs["state"].shape == (8,) and obs["state"].dtype == np.float32
        assert obs["instruction"] == t.info.instruction and obs["images"] == {}
        start = obs["state"][:3].copy()
        for _ in range(4):
            obs = env.step(np.array([0, 0, 0.5, 0, 0, 0, -1]))  # up, 2.5 cm per step commanded
        assert obs["state"][2] > start[2] + 0.005, tid  # it moves (near the top of its reach: slowly)
        assert not env.success()
        env.close()


def test_eval_seeds_replay_upstream_and_other_seeds_sample(physics):
    tid = "libero_object.pick_up_the_milk_and_place_it_in_the_basket"

    def milk(seed):
        env = physics.make_env(tid, seed)
        env.reset()
        p = env.robosuite_env.sim.data.body_xpos[env.robosuite_env.obj_body_id["milk_1"]].copy()
        env.close()
        return p

    a, b = milk(EVAL + 0), milk(EVAL + 0)
    np.testing.assert_allclose(a, b, atol=1e-9)  # deterministic
    assert np.linalg.norm(milk(EVAL + 1) - a) > 1e-3  # upstream's init states differ
    c, d = milk(SEED_BASE["context"]), milk(SEED_BASE["context"])
    np.testing.assert_allclose(c, d, atol=1e-9)
    assert np.linalg.norm(c - a) > 1e-3  # a sampled placement, not eval trial 0


def test_sampled_placement_puts_objects_that_start_on_a_fixture_on_it(physics):
    """A soft reset sampled a bowl "on the stove" from stale fixture poses: at the robot's base,
    a metre up. Sampled seeds take a hard reset: the bddl's (:init (On bowl stove_region)) holds,
    judged by LIBERO's own predicate, and the same seed gives the same placement."""
    tid = "libero_spatial.pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate"
    on_stove = ("on", "akita_black_bowl_1", "flat_stove_1_cook_region")

    def start(seed):
        env = physics.make_env(tid, seed)
        env.reset()
        rs = env.robosuite_env
        bowl = rs.sim.data.body_xpos[rs.obj_body_id["akita_black_bowl_1"]].copy()
        held = env.holds(on_stove)
        env.close()
        return bowl, held

    for seed in (SEED_BASE["train"], SEED_BASE["train"] + 1, SEED_BASE["context"]):
        bowl, held = start(seed)
        assert held, (seed, bowl)
    np.testing.assert_allclose(start(SEED_BASE["train"])[0], start(SEED_BASE["train"])[0], atol=1e-9)
