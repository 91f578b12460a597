"""Every task's scripted expert succeeds, and its predicates mean what they say."""

import numpy as np
import pytest

from ravla.data.scripted import rollout
from ravla_ur5e.tasks import TASKS

ALL = list(TASKS)


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL)
def test_expert_succeeds_and_predicates_fire(emb, task):
    for seed in (0, 1):
        env = emb.make_env(task, seed, render=False)
        try:
            assert not env.success() and not env.subgoal()
            data, ok = rollout(env, emb.expert(env))
            assert ok, f"{task} seed {seed}: expert failed after {len(data['action'])} steps"
            assert env.success() and env.subgoal()
            assert len(data["action"]) < env.task.max_steps
        finally:
            env.close()


@pytest.mark.parametrize("task", ALL)
def test_doing_nothing_neither_succeeds_nor_reaches_the_subgoal(emb, task):
    env = emb.make_env(task, 3, render=False)
    try:
        env.reset()
        for _ in range(15):
            env.step(np.array([0, 0, 0, 0, 0, 0, -1.0], dtype=np.float32))
            assert not env.success()
        assert not env.subgoal()
    finally:
        env.close()
