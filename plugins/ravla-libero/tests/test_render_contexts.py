"""Each LIBERO env renders in its own GL context, whatever env was built or used last.

robosuite's ``MjRenderContext.render`` never makes its context current: with two envs alive in
one process (``keep_envs``), a kept env reset after another one was built rendered with its own
MuJoCo context inside the other env's GL context — frames of the other scene, then black ones.
"""

import numpy as np
import pytest

from ravla.embodiment import SEED_BASE
from ravla_libero.embodiment import Libero

EVAL = SEED_BASE["eval"]
KETCHUP = "libero_object.pick_up_the_ketchup_and_place_it_in_the_basket"
STOVE = "libero_goal.turn_on_the_stove"
UP = np.array([0, 0, 0.5, 0, 0, 0, -1], np.float32)


def _frames(env, steps=2):
    obs = [env.reset()]
    for _ in range(steps):
        obs.append(env.step(UP))
    return [{c: im.copy() for c, im in o["images"].items()} for o in obs]


@pytest.mark.slow
def test_a_kept_env_renders_its_own_scene_after_another_env_was_built():
    emb = Libero(Libero.Options(keep_envs=2, settle_steps=1))
    try:
        env = emb.make_env(KETCHUP, EVAL)
        first = _frames(env)
        env.close()  # kept for reuse
        other = emb.make_env(STOVE, EVAL)  # a second env: its GL context is now the current one
        stove = _frames(other)
        other.close()
        env = emb.make_env(KETCHUP, EVAL)  # the kept ketchup env, soft reset to the same init state
        again = _frames(env)
        env.close()
    finally:
        emb.close()
    for a, b, s in zip(first, again, stove, strict=True):
        for cam in a:
            assert a[cam].mean() > 20, cam  # a lit scene, not a blank frame
            # the same scene rendered again: a soft reset to the same init state moves a few pixels
            # (0.2 % of the agentview's, 3 % of the close-up wrist's); the black frames were ~100 off
            assert np.abs(a[cam].astype(int) - b[cam]).mean() < 3, cam
            assert np.abs(a[cam].astype(int) - s[cam]).mean() > 5, cam  # and not the other env's
