"""The scripted experts succeed, judged by LIBERO's own check_success, on at least one task per suite."""

import numpy as np
import pytest

from ravla.embodiment import SEED_BASE, Expert

CASES = [  # (task, upstream init state) — one per suite
    ("libero_spatial.pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate", 0),
    ("libero_object.pick_up_the_alphabet_soup_and_place_it_in_the_basket", 0),
    ("libero_goal.turn_on_the_stove", 0),
    ("libero_10.LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket", 0),
]

HARD = [  # (task, init state): each failed before the expert learnt what its comment says
    # the second grasp's nearer finger frame is past the wrist joint's limit: turn the other way round
    ("libero_10.LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket", 3),
    # the init state starts the milk inside the table; it flies off and lands by the cream cheese
    ("libero_10.LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket", 0),
    # two moka pots on one stove: side by side, not the second onto the first
    ("libero_10.KITCHEN_SCENE8_put_both_moka_pots_on_the_stove", 0),
    # push the drawer shut tilted down, the wrist clear of the wine rack beside the cabinet
    ("libero_10.KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it", 0),
    # the bowl's rim slips out from between the pads: it did not come up with the hand, so grasp again
    ("libero_10.KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it", 6),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    "task,init",
    CASES + HARD,
    ids=[c[0].split(".")[0] for c in CASES] + [f"{c[0].split('.')[1][:24]}-{c[1]}" for c in HARD],
)
def test_expert_succeeds(physics, task, init):
    env = physics.make_env(task, SEED_BASE["eval"] + init)
    obs = env.reset()
    expert = physics.expert(env)
    assert isinstance(expert, Expert)
    done_at, sub_at = None, None
    for t in range(env.task.max_steps):
        a = expert.act(obs)
        assert a.shape == (7,) and np.all(np.abs(a) <= 1.0)
        obs = env.step(a)
        if sub_at is None and env.subgoal():
            sub_at = t
        if env.success():
            done_at = t
            break
    env.close()
    assert done_at is not None, f"{task} not solved in {env.task.max_steps} steps"
    assert sub_at is not None and sub_at <= done_at


@pytest.mark.slow
def test_expert_puts_a_bowl_upright_inside_an_open_drawer(physics):
    """KITCHEN_SCENE4 starts with the bottom drawer open and the middle drawer's handle just above it:
    the bowl goes in behind the drawer's front, dropped flat (LIBERO's In holds, the bowl upright)."""
    task = "libero_10.KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it"
    env = physics.make_env(task, SEED_BASE["eval"])
    obs = env.reset()
    expert = physics.expert(env)
    inside = ("in", "akita_black_bowl_1", "white_cabinet_1_bottom_region")
    for _ in range(250):
        obs = env.step(expert.act(obs))
        if env.holds(inside):
            break
    for _ in range(20):  # let it settle: still inside, still upright
        obs = env.step(expert.act(obs))
    up = expert.scene.d.xmat[expert.scene.body_id("akita_black_bowl_1")].reshape(3, 3)[:, 2]
    held = env.holds(inside)
    env.close()
    assert held
    assert up[2] > 0.95


@pytest.mark.slow
def test_bench_expert_rows_from_worker_processes_keep_task_order():
    """``ravla bench libero --workers 2``: each task in its own process, rows in the tasks' order."""
    from ravla_libero.bench import expert_rows

    tasks = ["libero_goal.turn_on_the_stove", "libero_goal.open_the_middle_drawer_of_the_cabinet"]
    rows = list(expert_rows(tasks, 1, workers=2))
    assert [r["task"] for r in rows] == tasks
    assert [r["success"] for r in rows] == [1, 1]
    assert all(r["mean_steps"] > 0 for r in rows)
