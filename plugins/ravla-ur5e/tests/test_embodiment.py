"""The plugin as ravla sees it: entry point, spec, tasks, groups, options errors."""

import numpy as np
import pytest

from ravla.embodiment import Embodiment, resolve_tasks
from ravla.errors import RavlaError
from ravla.registry import registry
from ravla_ur5e.embodiment import UR5e


def test_entry_point_builds_the_twin_from_a_spec_section():
    reg = registry()
    spec = reg.options("embodiments", {"kind": "ur5e", "backend": "sim", "image_size": 48}, where="embodiment")
    emb = reg.build("embodiments", spec)
    assert isinstance(emb, UR5e) and isinstance(emb, Embodiment)
    s = emb.spec()
    assert s.action_dim == 7 and s.state_dim == 13
    assert s.cameras == ("agentview", "wrist") and s.image_size == (48, 48) and s.control_hz == 10.0


def test_option_typos_and_unknown_cameras_are_errors():
    reg = registry()
    with pytest.raises(RavlaError, match="embodiment.image_sise"):
        reg.options("embodiments", {"kind": "ur5e", "image_sise": 64}, where="embodiment")
    with pytest.raises(RavlaError, match="cameras"):
        reg.options("embodiments", {"kind": "ur5e", "cameras": ["front"]}, where="embodiment")


def test_twelve_tasks_and_the_leave_one_out_groups(emb):
    tasks = emb.tasks()
    four = ["stack-box", "throw-trash", "close-drawer", "press-pedal"]
    assert len(tasks) >= 12 and all(t in tasks for t in four)
    assert all(tasks[t].subgoal for t in tasks) and all(tasks[t].max_steps > 0 for t in tasks)
    g = emb.groups()
    assert g["paper-four"] == four and len(g["train-extra"]) >= 8
    for t in four:
        train = resolve_tasks(emb, [f"loo-{t}-train"], where="tasks.train")
        assert t not in train and len(train) == 3 + len(g["train-extra"])
        assert g[f"loo-{t}-heldout"] == [t]
    with pytest.raises(RavlaError, match="unknown task or group"):
        resolve_tasks(emb, ["stack-boxes"], where="tasks.train")


def test_unknown_task_is_a_ravla_error(emb):
    with pytest.raises(RavlaError, match="unknown ur5e task"):
        emb.make_env("fold-laundry", 0)


def test_observation_matches_the_spec(emb):
    env = emb.make_env("stack-box", 0)
    try:
        obs = env.reset()
        assert set(obs["images"]) == {"agentview", "wrist"}
        assert all(im.shape == (64, 64, 3) and im.dtype == np.uint8 for im in obs["images"].values())
        assert obs["state"].shape == (13,) and obs["state"].dtype == np.float32
        assert obs["instruction"] == "put the small box on the large box"
        # the tool starts nearly straight down: small rotation vs TOOL_DOWN, gripper open
        assert np.linalg.norm(obs["state"][9:12]) < 0.4 and abs(obs["state"][12] - 0.085) < 1e-3
        with pytest.raises(RavlaError, match="7 finite numbers"):
            env.step(np.zeros(6))
    finally:
        env.close()
