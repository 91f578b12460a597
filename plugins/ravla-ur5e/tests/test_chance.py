"""Chance does not solve the twin's tasks: the random reference (uniformly random actions in the
action space, ``ravla.evaluate.scripted.RandomPolicy``) on a handful of evaluation seeds per task,
and the final states a contact task asks for (held, the arm clear, pressed by the gripper)."""

import numpy as np
import pytest

from ravla.bench.env import random_reference
from ravla.data.scripted import rollout
from ravla_ur5e.tasks import HOLD, TASKS

SEEDS = range(100_000, 100_010)  # the evaluation's first seeds
MOST = 1  # of the 10: more is far above the 5 % chance level the tasks are built for (50 seeds: bench env)


@pytest.mark.slow
@pytest.mark.parametrize("task", list(TASKS))
def test_a_random_walk_does_not_solve_the_task(emb, task):
    wins, trials = random_reference(emb, task, SEEDS)
    assert trials == len(SEEDS)
    assert wins <= MOST, f"{task}: random actions succeeded on {wins} of {trials} seeds"


@pytest.mark.slow
@pytest.mark.parametrize("task", ["close-drawer", "open-drawer", "press-pedal", "press-button"])
def test_a_contact_task_succeeds_only_once_its_final_state_held(emb, task):
    env = emb.make_env(task, 0, render=False)
    try:
        env.reset()
        data, ok = rollout(env, emb.expert(env))
        assert ok and TASKS[task].hold == HOLD > 1
        # the predicate held for the last HOLD steps of the demonstration and not at the step before
        env.reset()
        states = []
        for a in data["action"]:
            env.step(a)
            states.append(bool(TASKS[task].success(env)))
        held = len(states) - max(i for i, s in enumerate(states) if not s) - 1
        assert held == HOLD and env.success()
    finally:
        env.close()


@pytest.mark.slow
def test_a_pedal_down_without_the_gripper_on_it_is_no_press(emb):
    """The lid open and the pedal down (as a knock by an arm link leaves them), the gripper not on
    the pedal: no success, however long it lasts."""
    env = emb.make_env("press-pedal", 0, render=False)
    try:
        env.reset()
        for name, value in (("can_pedal", 0.25), ("can_lid", 1.0)):
            env.data.qpos[env.model.joint(name).qposadr[0]] = value
        for _ in range(HOLD + 2):
            env.step(np.array([0, 0, 0, 0, 0, 0, -1.0], dtype=np.float32))
            env.data.qpos[env.model.joint("can_pedal").qposadr[0]] = 0.25  # held down by no gripper
            env.data.qpos[env.model.joint("can_lid").qposadr[0]] = 1.0
        assert not TASKS["press-pedal"].success(env) and not env.success()
    finally:
        env.close()
