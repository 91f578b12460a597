"""Scripted policies on the real UR5e twin, through the worker pool: the expert's replay reaches
the expert's own success rate on the same seeds; a policy that outputs zeros reaches none."""

import numpy as np
import pytest

from ravla.evaluate.scripted import ExpertPolicy, ZeroPolicy
from ravla.registry import registry
from ravla.spec import EvaluateSpec
from ravla.stages.evaluate import evaluate_methods

SECTION = {"kind": "ur5e", "image_size": 48}
TASKS = ["press-pedal", "close-drawer"]
SEEDS = [100_000, 100_001, 100_002]


def expert_successes(emb, task, seeds, max_steps):
    """The expert alone, as the collect stage runs it: one action per step until success."""
    n = 0
    for seed in seeds:
        env = emb.make_env(task, seed, render=False)
        obs, expert = env.reset(), emb.expert(env)
        for _ in range(max_steps):
            obs = env.step(np.asarray(expert.act(obs), dtype=np.float32))
            if env.success():
                n += 1
                break
        env.close()
    return n


@pytest.mark.slow
def test_expert_replay_reaches_expert_rate_and_zeros_reach_none(tmp_path):
    reg = registry()
    emb = reg.build("embodiments", reg.options("embodiments", SECTION, where="embodiment"))
    budget = 200  # the expert needs about 100 steps (teleoperation pace)
    want = {t: expert_successes(emb, t, SEEDS, budget) for t in TASKS}
    ev = EvaluateSpec(trials_per_task=len(SEEDS), workers=2, max_steps=budget, replan_every=8)
    out = evaluate_methods(
        [("expert", ExpertPolicy, {"kind": "expert", "k": None}), ("zero", ZeroPolicy, {"kind": "method", "k": 0})],
        embodiment=emb,
        embodiment_section=SECTION,
        held=TASKS,
        seeds=SEEDS,
        groups={},
        ev=ev,
        out_dir=tmp_path,
    )
    for t in TASKS:
        assert out["methods"]["expert"]["rates"]["tasks"][t]["success"]["successes"] == want[t], t
        assert out["methods"]["zero"]["rates"]["tasks"][t]["success"]["successes"] == 0
        assert out["methods"]["zero"]["rates"]["tasks"][t]["subgoal"]["successes"] == 0
    assert sum(want.values()) > 0
    assert out["seeds"] == {t: SEEDS for t in TASKS}
    videos = {(v["task"], v["outcome"]) for v in out["methods"]["zero"]["videos"]}
    assert videos == {(t, "failure") for t in TASKS}
