"""Each LIBERO env renders in its own GL context, whatever happened to the current one.

robosuite's ``MjRenderContext.render`` never makes its context current, and the current one
changes behind an env's back (another env built; any context freed or garbage-collected calls
``eglReleaseThread``), and freeing a context deleted the current one's framebuffers. Measured
before the fixes: a kept env reset after another env was built drew black frames; after three tasks
in one process, the agentview image of a kept env was the wrist camera's; a kept env reused after
another env was closed while its context was current drew black in every later trial. Each case
here compares a frame with the same init state rendered by a fresh process-local env, built last
(its context current), which is right by construction.
"""

import gc

import numpy as np
import pytest

from ravla.embodiment import SEED_BASE
from ravla_libero.embodiment import Libero

EVAL = SEED_BASE["eval"]
KETCHUP = "libero_object.pick_up_the_ketchup_and_place_it_in_the_basket"
TOMATO = "libero_object.pick_up_the_tomato_sauce_and_place_it_in_the_basket"
BOWL = "libero_spatial.pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate"
STOVE = "libero_goal.turn_on_the_stove"
UP = np.array([0, 0, 0.5, 0, 0, 0, -1], np.float32)


def _frames(emb, task, seed, steps=1):
    env = emb.make_env(task, EVAL + seed)
    obs = [env.reset()]
    for _ in range(steps):
        obs.append(env.step(UP))
    env.close()
    return [{c: im.copy() for c, im in o["images"].items()} for o in obs]


def _same_scene(a, b, where):
    for cam in a:
        assert a[cam].mean() > 20, (where, cam)  # a lit scene, not a blank frame
        # a soft reset to the same init state moves a few pixels (0.2 % of the agentview's, 3 % of
        # the close-up wrist's); the black frames and the swapped camera were 45-100 off
        assert np.abs(a[cam].astype(int) - b[cam]).mean() < 3, (where, cam)


@pytest.mark.slow
def test_kept_envs_render_their_own_scene_and_camera():
    emb = Libero(Libero.Options(keep_envs=2, settle_steps=1))
    try:
        first = _frames(emb, KETCHUP, 0)
        stove = _frames(emb, STOVE, 0)  # a second env: its context is the current one now
        again = _frames(emb, KETCHUP, 0)  # the kept ketchup env, soft reset to the same state
        _frames(emb, BOWL, 0)  # a third task: the oldest kept env (stove) is closed, its context freed
        # while the bowl env's context is current
        bowl_kept = _frames(emb, BOWL, 1)  # the bowl env reused
        gc.collect()  # and anything unreachable collected (a freed context releases the current one)
        tomato_new = _frames(emb, TOMATO, 0)
        stove_new = _frames(emb, STOVE, 1)  # built again: the first stove env was closed
    finally:
        emb.close()
    fresh = Libero(Libero.Options(keep_envs=0, settle_steps=1))
    try:
        stove_fresh = _frames(fresh, STOVE, 1)
        tomato_fresh = _frames(fresh, TOMATO, 0)
        bowl_fresh = _frames(fresh, BOWL, 1)
    finally:
        fresh.close()
    for a, b, s in zip(first, again, stove, strict=True):
        _same_scene(a, b, "ketchup kept")
        for cam in a:
            assert np.abs(a[cam].astype(int) - s[cam]).mean() > 5, cam  # and not the other env's
    for a, b in zip(bowl_kept, bowl_fresh, strict=True):
        _same_scene(a, b, "bowl kept, after another env was closed")
    for a, b in zip(stove_new, stove_fresh, strict=True):
        _same_scene(a, b, "stove built again")
    for a, b in zip(tomato_new, tomato_fresh, strict=True):
        _same_scene(a, b, "tomato")
