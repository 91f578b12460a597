"""The ``random`` reference row (uniformly random actions in the action space, seeded per trial) and
the report's flag on successes in under half the expert's steps, on the point-mass embodiment."""

import json

import numpy as np
import pytest
from PIL import Image
from toy import ToyEmbodiment, ToyExpert

from ravla.embodiment import EmbodimentSpec
from ravla.errors import RavlaError
from ravla.evaluate.report import short_successes, write_report
from ravla.evaluate.scripted import ExpertPolicy, RandomPolicy, ZeroPolicy
from ravla.spec import EvaluateSpec
from ravla.stages.evaluate import evaluate_methods

SEEDS = list(range(100_000, 100_006))


def draws(policy, task, seed, n=200):
    policy.start_trial(task, seed)
    return np.concatenate([policy.infer({})["actions"] for _ in range(n)])  # (n, A)


def test_random_actions_stay_inside_the_action_space_and_differ_between_trials_and_seeds():
    policy = RandomPolicy(ToyEmbodiment())
    a = draws(policy, "reach-left", 100_000)
    assert a.shape == (200, 3) and a.dtype == np.float32
    assert np.all(np.abs(a[:, :2]) <= 0.05) and a[:, :2].std() > 0.02  # spread over the range, not at 0
    assert set(np.unique(a[:, 2])) == {-1.0, 1.0}  # the gripper dimension open or closed
    assert np.array_equal(a, draws(policy, "reach-left", 100_000))  # a trial is fixed by (task, seed)
    assert not np.allclose(a, draws(policy, "reach-left", 100_001))  # another seed
    assert not np.allclose(a, draws(policy, "reach-right", 100_000))  # another task, the same seed
    assert len({tuple(x) for x in a}) == len(a)  # a fresh draw every step


def test_the_random_reference_draws_inside_the_ur5e_action_space():
    from ravla_ur5e.embodiment import UR5e
    from ravla_ur5e.env import MAX_DPOS, MAX_DROT

    a = draws(RandomPolicy(UR5e()), "close-drawer", 100_000, n=500).astype(np.float64)
    assert np.all(np.abs(a[:, :3]) <= MAX_DPOS + 1e-7) and np.abs(a[:, :3]).max() > 0.9 * MAX_DPOS
    assert np.all(np.linalg.norm(a[:, 3:6], axis=1) <= MAX_DROT + 1e-6)  # never clipped by the twin
    assert set(np.unique(a[:, 6])) == {-1.0, 1.0}


class NoRange(ToyEmbodiment):
    def spec(self):
        return EmbodimentSpec(("dx", "dy", "grip"), ("x", "y", "grip"), ("top",), (12, 12), 10.0)


def test_an_embodiment_without_an_action_range_is_refused_in_one_line():
    with pytest.raises(RavlaError, match="declares no action_range") as e:
        RandomPolicy(NoRange())
    assert "\n" not in str(e.value) and e.value.where == "evaluate.random_reference"


class SlowExpert(ToyExpert):
    def act(self, obs):
        return np.array([*np.clip(self.env.target - self.env.p, -0.012, 0.012), 1.0], dtype=np.float32)


class SlowToy(ToyEmbodiment):
    """The expert creeps at 1.2 cm a step: a policy at full speed succeeds in under half its steps."""

    def tasks(self):
        return {t: type(i)(i.id, i.instruction, 80, i.subgoal) for t, i in super().tasks().items()}

    def expert(self, env):
        return SlowExpert(env)


class Dash:
    """Straight to the target at the action space's limit (privileged, like the expert)."""

    def attach(self, env):
        self.env = env

    def reset(self):
        pass

    def infer(self, obs):
        d = self.env.target - self.env.p
        return {"actions": np.array([[*np.clip(d, -0.05, 0.05), 1.0]], dtype=np.float32)}


def test_the_random_row_is_a_reference_and_a_short_success_is_flagged_with_a_frame_strip(tmp_path):
    emb = SlowToy()
    held = ["reach-left", "reach-right"]
    ev = EvaluateSpec(trials_per_task=len(SEEDS), replan_every=4, sctx_samples=10, video_stride=1)
    evaluation = evaluate_methods(
        [
            ("expert", ExpertPolicy, {"kind": "expert", "k": None}),
            ("random", RandomPolicy, {"kind": "random", "k": None, "reference": True}),
            ("zero", ZeroPolicy, {"kind": "method", "k": 0, "grounding": {"kind": "none"}}),
            ("dash", lambda _e: Dash(), {"kind": "method", "k": 0, "grounding": {"kind": "none"}}),
        ],
        embodiment=emb,
        embodiment_section={},
        held=held,
        seeds=SEEDS,
        groups={},
        ev=ev,
        out_dir=tmp_path / "evaluate",
    )
    rand = evaluation["methods"]["random"]
    assert rand["reference"] and [t["seed"] for t in rand["trials"]] == SEEDS * 2  # every task, every seed
    expert_steps = {(t["task"], t["seed"]): t["steps"] for t in evaluation["methods"]["expert"]["trials"]}
    dash = evaluation["methods"]["dash"]["trials"]
    assert all(t["success"] and t["steps"] < expert_steps[t["task"], t["seed"]] / 2 for t in dash)
    short = short_successes(evaluation)
    assert {(x["method"], x["task"], x["seed"]) for x in short} == {("dash", t["task"], t["seed"]) for t in dash}
    out = tmp_path / "report"
    summary = write_report(evaluation, out, info={"name": "toy", "versions": {}}, evaluation_dir=tmp_path / "evaluate")
    results = json.loads((out / "results.json").read_text())
    assert "random" in results["evaluation"]["methods"] and len(results["short_successes"]) == len(dash)
    row = next(r for r in summary["table"].splitlines() if r.startswith("| random |"))
    assert "**" not in row  # a reference is never the bold best
    md = (out / "report.md").read_text()
    assert "## Successes in under half the expert's steps" in md
    # a flagged success whose frames evaluate kept (at least the lowest seed's success video of each
    # task) gets a strip; the others say that no frames were kept
    strips = sorted((out / "short").glob("*.png"))
    assert {f"dash__{t}__{SEEDS[0]}.png" for t in held} <= {p.name for p in strips}
    for p in strips:
        assert f"]({p.relative_to(out)})" in md
        with Image.open(p) as im:
            assert im.size[0] > 4 * im.size[1]  # frames side by side
    assert md.count("not kept") == len(dash) - len(strips)


def test_a_method_named_like_a_reference_row_is_refused_in_one_line(tmp_path):
    import ravla

    p = tmp_path / "spec.yaml"
    p.write_text(
        "name: clash\nembodiment: {kind: ur5e}\ntasks: {train: [press-button], held_out: [close-drawer]}\n"
        "methods: [{name: random, grounding: {kind: none}}]\nevaluate: {random_reference: true}\n"
    )
    with pytest.raises(RavlaError, match="'random' is the name of evaluate's random reference row") as e:
        ravla.load_spec(p)
    assert "\n" not in str(e.value)
    assert ravla.load_spec(p, ["evaluate.random_reference=false"]).methods[0].name == "random"
