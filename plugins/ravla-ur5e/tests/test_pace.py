"""The twin at the paper's pace: teleoperation-speed experts whose demonstrations last about as
long as the paper's (128 steps at 10 Hz, appendix B), on instances varied enough that another
demonstration's actions, replayed open-loop, miss."""

import numpy as np
import pytest

from ravla.bench.env import expert_demos, replay, replay_reference
from ravla_ur5e.expert import ACCEL, GRASP_HOLD, STILL, TRANSIT
from ravla_ur5e.tasks import PAPER_FOUR

SEEDS = range(3)


@pytest.fixture(scope="module")
def paper_demos(emb):
    return {task: expert_demos(emb, task, SEEDS) for task in PAPER_FOUR}


@pytest.mark.parametrize("task", PAPER_FOUR)
def test_paper_tasks_last_as_long_as_a_teleoperated_demonstration(paper_demos, emb, task):
    demos = paper_demos[task]
    assert all(d.success for d in demos)
    lengths = [len(d.actions) for d in demos]
    assert 80 <= np.mean(lengths) <= 160, lengths
    assert min(lengths) >= 60, lengths
    # the task's limit leaves a policy about twice the expert's time
    assert 1.5 * np.mean(lengths) <= emb.tasks()[task].max_steps <= 2.5 * np.mean(lengths)


@pytest.mark.parametrize("task", PAPER_FOUR)
def test_expert_moves_at_teleoperation_speed_with_smooth_accelerations(paper_demos, task):
    for d in paper_demos[task]:
        move = d.actions[:, :3]
        assert np.linalg.norm(move, axis=1).max() <= TRANSIT + 1e-6  # <= 8 cm/s, the action space allows 50
        assert np.linalg.norm(np.diff(move, axis=0), axis=1).max() <= ACCEL + 1e-6
        assert np.linalg.norm(move, axis=1)[:3].max() < 3 * ACCEL + 1e-6  # starts from rest


@pytest.mark.parametrize("task", ["stack-box", "throw-trash"])
def test_expert_holds_still_at_the_grasp(paper_demos, task):
    for d in paper_demos[task]:
        closed = d.actions[:, 6] > 0
        first = int(np.argmax(closed))
        moving = np.linalg.norm(d.actions[first : first + GRASP_HOLD, :3], axis=1)
        assert not closed[:first].any() and closed[first : first + GRASP_HOLD].all()
        # the hand comes to rest within two steps of the fingers closing and waits there
        assert moving[2:].max() <= STILL + 1e-6 and moving.sum() < 0.01, moving


# the success check's tolerance for each paper task, m: how far an instance may move before a
# copied motion misses (drawer closed within 5 mm; the pedal plate's and the boxes' half widths)
TOLERANCE = {"close-drawer": 0.005, "press-pedal": 0.05, "stack-box": 0.05, "throw-trash": 0.08}


@pytest.mark.parametrize("task", PAPER_FOUR)
def test_layouts_vary_by_more_than_the_success_tolerance(emb, task):
    layouts, starts = [], []
    for seed in range(6):
        env = emb.make_env(task, seed, render=False)
        try:
            layouts.append(env.layout())
            starts.append(env.reset()["state"][6:9])
        finally:
            env.close()
    layouts, starts = np.stack(layouts), np.stack(starts)
    xy = layouts.reshape(len(layouts), -1, 4)[:, :, :2]  # (seeds, bodies, xy)
    spread = xy.max(axis=0) - xy.min(axis=0)
    assert (spread > TOLERANCE[task]).all(axis=-1).any(), spread  # some focus body moves in x and y
    assert (starts.max(axis=0) - starts.min(axis=0) > 0.08).all()  # and the arm starts elsewhere


def test_replayed_demonstration_misses_where_the_expert_succeeds(emb):
    demos = expert_demos(emb, "press-pedal", range(8))
    expert = sum(d.success for d in demos)
    wins, trials = replay_reference(emb, "press-pedal", demos)
    assert expert == 8 and trials == 8
    assert wins <= 3  # copying the nearest other demonstration open-loop mostly misses the pedal
    # and not because replay is broken: a demonstration replayed on its own instance succeeds
    assert replay(emb, "press-pedal", demos[0].seed, demos[0].actions)


def test_bench_env_reports_lengths_and_the_replay_reference(emb):
    from ravla.bench.env import measure

    out = measure(emb, ["press-button"], steps=10, expert_seeds=3, demos=1)
    (row,) = out["tasks"]
    assert row["expert_success"] == 3 and row["replay_trials"] == 3 and 0 <= row["replay_success"] <= 3
    assert row["min_steps"] <= row["mean_steps"] <= row["max_steps"] and row["min_steps"] > 20
    assert out["summary"]["replay_success_max"] == row["replay_success"] / 3
    assert row["random_trials"] == 3 and row["random_success"] == 0  # random actions do not press it
    assert out["summary"]["random_success_max"] == 0
