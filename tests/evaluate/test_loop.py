"""The evaluation loop, S_ctx and the report on a point-mass embodiment (fast; the MuJoCo twin's
versions are in test_ur5e.py)."""

import json
import re

import numpy as np
import pytest
from PIL import Image
from scripted_policies import CopyRetrieved, IgnoresContext, toy_buffer
from toy import ToyEmbodiment

from ravla.evaluate.report import write_report
from ravla.evaluate.rollout import rollout
from ravla.evaluate.scripted import ExpertPolicy, ZeroPolicy
from ravla.evaluate.sensitivity import contextual_sensitivity
from ravla.spec import EvaluateSpec
from ravla.stages.evaluate import evaluate_methods

SEEDS = list(range(100_000, 100_008))


class Counting:
    def __init__(self):
        self.calls = 0

    def reset(self):
        pass

    def infer(self, obs):
        self.calls += 1
        return {"actions": np.zeros((16, 3), np.float32)}


def expert_success(emb, task, seeds):
    n = 0
    for s in seeds:
        env = emb.make_env(task, s)
        obs, ex = env.reset(), emb.expert(env)
        for _ in range(env.task.max_steps):
            obs = env.step(ex.act(obs))
            if env.success():
                n += 1
                break
    return n


def test_rollout_replans_every_n_steps_until_budget():
    emb = ToyEmbodiment()
    p = Counting()
    r = rollout(emb.make_env("reach-left", 1), p, seed=1, replan_every=4, max_steps=20)
    assert p.calls == 5 and r.trial.steps == 20 and r.trial.chunks == 5 and not r.trial.success
    assert len(r.latencies) == 5


def test_expert_replay_reaches_expert_rate_and_zero_reaches_none(tmp_path):
    emb = ToyEmbodiment()
    held = ["reach-left", "reach-right"]
    want = {t: expert_success(emb, t, SEEDS) for t in held}
    assert 0 < want["reach-left"] < len(SEEDS)  # the clumsy seeds make this a real comparison
    ev = EvaluateSpec(trials_per_task=len(SEEDS), replan_every=8, sctx_samples=50)
    out = evaluate_methods(
        [("expert", ExpertPolicy, {"kind": "expert", "k": None}), ("zero", ZeroPolicy, {"kind": "method", "k": 0})],
        embodiment=emb,
        embodiment_section={},
        held=held,
        seeds=SEEDS,
        groups={},
        ev=ev,
        out_dir=tmp_path,
    )
    for t in held:
        got = out["methods"]["expert"]["rates"]["tasks"][t]["success"]
        assert got["successes"] == want[t] and got["trials"] == len(SEEDS)
        assert out["methods"]["zero"]["rates"]["tasks"][t]["success"]["successes"] == 0
        assert out["methods"]["zero"]["rates"]["tasks"][t]["subgoal"]["successes"] == 0
    assert [t["seed"] for t in out["methods"]["zero"]["trials"][: len(SEEDS)]] == SEEDS


def test_sctx_is_zero_without_context_use_and_positive_when_copying():
    emb = ToyEmbodiment()
    buf = toy_buffer(emb, ["reach-left", "reach-right", "reach-down"], [5, 6])
    obs = [emb.make_env("reach-left", s).reset() for s in range(20)]
    ignoring = contextual_sensitivity(IgnoresContext(buf), obs, 200, seed=0)
    copying = contextual_sensitivity(CopyRetrieved(buf), obs, 200, seed=0)
    assert ignoring["n"] == 200 and ignoring["mean"] == 0.0
    assert copying["n"] == 200 and copying["mean"] > 0.01


def test_report_files_exist_and_parse(tmp_path):
    emb = ToyEmbodiment()
    held = ["reach-left", "reach-right"]
    buf = toy_buffer(emb, held + ["reach-down"], [5, 6])
    ev = EvaluateSpec(trials_per_task=4, replan_every=4, sctx_samples=40, video_stride=1)
    copy = lambda _e: CopyRetrieved(buf)  # noqa: E731  (in-process: no pickling needed)
    evaluation = evaluate_methods(
        [
            ("expert", ExpertPolicy, {"kind": "expert", "k": None}),
            ("zero", ZeroPolicy, {"kind": "method", "k": 0, "grounding": {"kind": "none"}}),
            ("copy", copy, {"kind": "method", "k": 1, "grounding": {"kind": "ricl"}, "retriever": {"kind": "state"}}),
        ],
        embodiment=emb,
        embodiment_section={},
        held=held,
        seeds=SEEDS[:4],
        groups={"toy-side": held},
        ev=ev,
        out_dir=tmp_path / "evaluate",
    )
    assert evaluation["methods"]["copy"]["sctx"]["mean"] > 0
    assert evaluation["methods"]["copy"]["retrieval_same_task"] is not None
    over_time = evaluation["methods"]["copy"]["retrieval_over_time"]
    copy_trials = evaluation["methods"]["copy"]["trials"]
    assert over_time["chunks"] == sum(t["chunks"] for t in copy_trials)  # one top-1 retrieval per chunk
    assert over_time["trials"] == len(copy_trials) and set(over_time["tasks"]) == set(held)
    assert sum(f["chunks"] for f in over_time["by_fifth"]) == over_time["chunks"]
    assert over_time["same_task"] == pytest.approx(evaluation["methods"]["copy"]["retrieval_same_task"])
    assert over_time["abs_lag"] is not None and over_time["distance"] is not None
    assert evaluation["methods"]["zero"]["retrieval_over_time"] is None  # it retrieves nothing
    assert sorted(evaluation["methods"]["copy"]["latency_by_k"], key=int) == ["1", "2", "4", "8"]
    assert evaluation["methods"]["zero"]["latency_by_k"] == {}  # no context hooks, no curve
    out = tmp_path / "report"
    info = {
        "name": "toy",
        "versions": {},
        "stage_seconds": {"pretrain": 5000.0, "evaluate": 60.0},
        "resumed_seconds": {"pretrain": 2000.0},  # the run went on from a checkpoint an earlier process wrote
    }
    summary = write_report(evaluation, out, info=info, evaluation_dir=tmp_path / "evaluate")
    results = json.loads((out / "results.json").read_text())
    assert set(results["evaluation"]["methods"]) == {"expert", "zero", "copy"}
    for png in ("success_per_task.png", "latency_vs_k.png", "sctx_vs_success.png"):
        with Image.open(out / png) as im:
            im.verify()
    gifs = sorted((out / "videos").glob("*.gif"))
    assert any("expert__reach-left__success" in g.name for g in gifs)
    assert any("zero__reach-left__failure" in g.name for g in gifs)
    for g in gifs:
        with Image.open(g) as im:
            assert im.n_frames > 1
    md = (out / "report.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    for name in ("expert", "zero", "copy"):
        assert any(line.startswith(f"| {name} |") for line in rows), name
    assert "| Method | reach-left: *approach* | reach-left: success" in summary["table"]
    assert "### Retrieval in the rollouts, over time" in md
    assert any(line.startswith("| copy | ") and line.count("(") == 5 for line in rows)  # five fifths with lags
    assert "Wall time of the stages: 5060 s (pretrain 5000 s (2000 s of it before a resume), evaluate 60 s)." in md
    assert summary["videos"] == len(gifs)


def _fold(tmp_path, task, n_ctx, in_distribution=()):
    emb = ToyEmbodiment()
    ev = EvaluateSpec(trials_per_task=4, replan_every=4, sctx_samples=10, videos=False)
    e = evaluate_methods(
        [
            ("expert", ExpertPolicy, {"kind": "expert", "k": None}),
            ("ra-vla", ZeroPolicy, {"kind": "method", "k": 1, "grounding": {"kind": "pairwise"}}),
            # a reference row that succeeds (replay's place): never the bold "best learned method"
            ("replay", ExpertPolicy, {"kind": "method", "k": 1, "grounding": {"kind": "replay"}, "reference": True}),
        ],
        embodiment=emb,
        embodiment_section={},
        held=[task, *in_distribution],
        seeds=SEEDS[:4],
        groups={"in-distribution": list(in_distribution)} if in_distribution else {},
        ev=ev,
        out_dir=tmp_path / task / "evaluate",
        in_distribution=in_distribution,
    )
    e["context"] = {"demos_per_task": n_ctx, "seeds": {task: [10_000 + i for i in range(n_ctx)]}}
    write_report(
        e,
        tmp_path / task / "report",
        info={"name": f"fold-{task}", "versions": {}, "command": f"ravla compose loo.yaml -o name={task}"},
    )
    return tmp_path / task


def test_leave_one_out_folds_merge_into_one_table(tmp_path):
    from ravla.evaluate.merge import load_results, sizes_table, write_merged

    folds = [_fold(tmp_path, "reach-left", 1), _fold(tmp_path, "reach-right", 2)]
    summary = write_merged(folds, tmp_path / "merged", name="toy-loo")
    merged = json.loads((tmp_path / "merged" / "results.json").read_text())["evaluation"]
    assert merged["held_out"] == ["reach-left", "reach-right"]
    assert merged["methods"]["expert"]["rates"]["average"]["success"]["trials"] == 8
    assert "reach-right: success" in summary["table"]
    md = (tmp_path / "merged" / "report.md").read_text()
    assert "- `ravla compose loo.yaml -o name=reach-left`" in md and "name=reach-right`" in md
    table = sizes_table([load_results(f) for f in folds])
    assert table.splitlines()[0] == "| | 1 | 2 |"
    assert merged["methods"]["replay"]["reference"] is True and "**" not in summary["table"]


def test_only_learned_methods_are_bold_when_a_reference_ties_the_best(tmp_path):
    from ravla.evaluate.report import main_table

    ev = EvaluateSpec(trials_per_task=2, replan_every=4, sctx_samples=10, videos=False)
    evaluation = evaluate_methods(
        [
            ("expert", ExpertPolicy, {"kind": "expert", "k": None}),
            ("vanilla", ZeroPolicy, {"kind": "method", "k": 0, "grounding": {"kind": "none"}}),
            ("ricl-r", ExpertPolicy, {"kind": "method", "k": 1, "grounding": {"kind": "ricl"}}),
            ("replay", ExpertPolicy, {"kind": "method", "k": 1, "grounding": {"kind": "replay"}, "reference": True}),
        ],
        embodiment=ToyEmbodiment(),
        embodiment_section={},
        held=["reach-left"],
        seeds=SEEDS[:2],
        groups={},
        ev=ev,
        out_dir=tmp_path / "evaluate",
    )
    rows = {line.split(" | ")[0][2:]: line for line in main_table(evaluation).splitlines() if line.startswith("| ")}
    assert "**1.000**" in rows["ricl-r"] and "**" not in rows["replay"] and "**" not in rows["expert"]
    assert "**" not in rows["vanilla"]


def test_a_rewritten_report_leaves_a_hard_linked_copy_of_the_store_alone(tmp_path):
    fold = _fold(tmp_path / "store", "reach-left", 1)
    original, copy = fold / "report", tmp_path / "copy" / "report"
    copy.mkdir(parents=True)
    for f in original.iterdir():  # the copy as `cp -al store copy` makes it: the same inodes
        if f.is_file():
            (copy / f.name).hardlink_to(f)
    kept = {f.name: f.read_bytes() for f in copy.iterdir()}
    assert "results.json" in kept and "report.md" in kept and "success_per_task.png" in kept
    _fold(tmp_path / "store", "reach-left", 2)  # the report written again into the original
    assert json.loads((original / "results.json").read_text())["evaluation"]["context"]["demos_per_task"] == 2
    assert {f.name: f.read_bytes() for f in copy.iterdir()} == kept
    assert not [f.name for f in original.iterdir() if f.name.startswith(".")]  # no temporary left


def test_merged_folds_keep_each_fold_s_videos_apart(tmp_path):
    from ravla.evaluate.merge import write_merged

    folds = [
        _fold(tmp_path / "a", "reach-left", 1, in_distribution=["reach-right"]),
        _fold(tmp_path / "b", "reach-right", 1, in_distribution=["reach-left"]),
    ]
    for fold in folds:  # both folds roll out ra-vla on both tasks: the same GIF names, other rollouts
        (fold / "report" / "videos").mkdir()
        (fold / "report" / "videos" / "ra-vla__reach-left__failure.gif").write_bytes(str(fold).encode())
    write_merged(folds, tmp_path / "merged", name="toy-loo")
    got = {
        p.relative_to(tmp_path / "merged" / "videos").as_posix(): p.read_bytes()
        for p in (tmp_path / "merged" / "videos").rglob("*.gif")
    }
    assert got == {
        "fold-reach-left/ra-vla__reach-left__failure.gif": str(folds[0]).encode(),
        "fold-reach-right/ra-vla__reach-left__failure.gif": str(folds[1]).encode(),
    }
    linked = tmp_path / "linked.gif"  # a hard-linked copy of the merged folder keeps its GIF on a re-merge
    linked.hardlink_to(tmp_path / "merged" / "videos" / "fold-reach-left" / "ra-vla__reach-left__failure.gif")
    (folds[0] / "report" / "videos" / "ra-vla__reach-left__failure.gif").write_bytes(b"another rollout")
    write_merged(folds, tmp_path / "merged", name="toy-loo")
    assert (tmp_path / "merged" / "videos" / "fold-reach-left" / "ra-vla__reach-left__failure.gif").read_bytes() == (
        b"another rollout"
    )
    assert linked.read_bytes() == str(folds[0]).encode()


def test_merged_folds_keep_ricl_s_weight_distribution(tmp_path):
    from ravla.evaluate.merge import write_merged
    from ravla.evaluate.metrics import weight_stats

    weights = [[0.1, 0.2, 0.95, 0.6], [0.3, 0.7, 0.95, 0.95, 0.8, 0.4]]
    folds = [_fold(tmp_path, "reach-left", 1), _fold(tmp_path, "reach-right", 1)]
    for fold, w in zip(folds, weights, strict=True):
        f = fold / "report" / "results.json"
        r = json.loads(f.read_text())
        r["evaluation"]["methods"]["ra-vla"]["interpolation"] = weight_stats(w, 0.95)
        f.write_text(json.dumps(r))
    write_merged(folds, tmp_path / "merged", name="toy-loo")
    got = json.loads((tmp_path / "merged" / "results.json").read_text())["evaluation"]["methods"]["ra-vla"]
    want = weight_stats(weights[0] + weights[1], 0.95)
    w = got["interpolation"]
    assert w["n"] == 10 and w["cap"] == 0.95
    for k in ("mean", "below_half", "at_cap", "min", "max"):
        assert abs(w[k] - want[k]) < 1e-12, k
    assert "### RICL's interpolation weight" in (tmp_path / "merged" / "report.md").read_text()


def test_folds_that_roll_out_each_others_held_out_task_in_distribution_merge(tmp_path):
    """Fold A holds reach-left out and trains on reach-right, fold B the other way round; each also
    rolls out a training task in distribution. The merged table keeps those per fold, outside the
    average, instead of refusing a task 'held out in more than one fold'."""
    from ravla.evaluate.merge import write_merged

    folds = [
        _fold(tmp_path / "a", "reach-left", 1, in_distribution=["reach-right"]),
        _fold(tmp_path / "b", "reach-right", 1, in_distribution=["reach-left"]),
    ]
    summary = write_merged(folds, tmp_path / "merged", name="toy-loo")
    merged = json.loads((tmp_path / "merged" / "results.json").read_text())["evaluation"]
    inside = ["reach-right [fold-reach-left]", "reach-left [fold-reach-right]"]
    assert merged["held_out"] == ["reach-left", "reach-right", *inside]
    assert merged["in_distribution"] == inside
    expert = merged["methods"]["expert"]["rates"]
    assert expert["average"]["success"]["trials"] == 8  # the two held-out tasks, not the in-distribution rows
    assert {t: expert["tasks"][t]["success"]["trials"] for t in inside} == dict.fromkeys(inside, 4)
    assert merged["groups"]["in-distribution"] == inside
    assert sum(t["task"] in inside for t in merged["methods"]["ra-vla"]["trials"]) == 8
    assert "reach-left [fold-reach-right] (in distribution): success" in summary["table"]
    assert "Average (held-out)" in summary["table"]


class _Chunked:
    """Plans 16 steps toward the target from the observed position (open loop within the chunk)."""

    def __init__(self, target):
        self.target = np.asarray(target, np.float32)

    def reset(self):
        pass

    def infer(self, obs):
        d = np.clip((self.target - obs["state"][:2]) / 16, -0.05, 0.05)
        return {"actions": np.tile([*d, 1.0], (16, 1)).astype(np.float32)}


def test_steps_inside_a_chunk_are_blind_when_the_env_can_and_nothing_else_changes():
    from toy import TARGETS, ToyEnv

    class BlindEnv(ToyEnv):
        observed = blind = 0

        def step(self, action):
            self.observed += 1
            return super().step(action)

        def step_blind(self, action):
            self.blind += 1
            super().step(action)

    emb = ToyEmbodiment()
    task = emb.tasks()["reach-left"]
    plain = rollout(ToyEnv(task, 3), _Chunked(TARGETS["reach-left"]), seed=3, replan_every=8, max_steps=36)
    env = BlindEnv(task, 3)
    fast = rollout(env, _Chunked(TARGETS["reach-left"]), seed=3, replan_every=8, max_steps=36)
    assert fast.trial == plain.trial and fast.trial.success and (fast.trial.steps, fast.trial.chunks) == (31, 4)
    assert env.observed == 3 and env.blind == 28  # one observed step per chunk (the one the next plan reads)
    vid = BlindEnv(task, 3)
    with_video = rollout(
        vid, _Chunked(TARGETS["reach-left"]), seed=3, replan_every=8, max_steps=36, record_video=True, video_stride=2
    )
    assert with_video.trial == plain.trial and vid.observed == 15  # every video frame (even steps) is rendered
    assert len(with_video.frames) == 16  # the first and 15; success came on a blind step: no stale last frame


def test_the_log_line_gives_the_in_distribution_rate_when_it_has_as_many_trials_as_the_held_out(tmp_path, caplog):
    """One held-out and one in-distribution task: the same trial count, different tasks."""
    import logging

    with caplog.at_level(logging.INFO, logger="ravla.stages.evaluate"):
        _fold(tmp_path, "reach-left", 1, in_distribution=["reach-right"])
    line = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("method expert:"))
    assert re.search(r"success [01]\.\d{3} over 4 trials, in distribution [01]\.\d{3} over 4 ", line), line


class Killed(Exception):
    """What a kill is to the stage: it stops during a method's rollouts."""


def test_an_evaluate_run_killed_during_a_method_goes_on_with_it_and_keeps_the_finished_ones(tmp_path):
    from ravla.stages.evaluate import Kept

    emb = ToyEmbodiment()
    held = ["reach-left", "reach-right"]
    buf = toy_buffer(emb, held + ["reach-down"], [5, 6])
    ev = EvaluateSpec(trials_per_task=3, replan_every=4, sctx_samples=20, video_stride=1)
    built: list[str] = []

    def factory(name, cls, fail=False):
        def make(_emb):
            built.append(name)
            if fail:
                raise Killed
            return cls(buf) if cls is CopyRetrieved else cls(_emb)

        return make

    def entries(fail=False):
        return [
            ("expert", factory("expert", ExpertPolicy), {"kind": "expert", "k": None}),
            ("zero", factory("zero", ZeroPolicy), {"kind": "method", "k": 0, "grounding": {"kind": "none"}}),
            (
                "copy",
                factory("copy", CopyRetrieved, fail),
                {"kind": "method", "k": 1, "grounding": {"kind": "ricl"}, "retriever": {"kind": "state"}},
            ),
        ]

    def evaluate(out, kept, fail=False):
        kw = dict(embodiment=emb, embodiment_section={}, held=held, seeds=SEEDS[:3], groups={"toy": held}, ev=ev)
        return evaluate_methods(entries(fail), out_dir=out, kept=kept, **kw)

    whole = evaluate(tmp_path / "whole", None)
    root = tmp_path / ".resume" / "evaluate" / "key"
    with pytest.raises(Killed):
        evaluate(tmp_path / "cut", Kept(root), fail=True)
    assert sorted(p.name for p in (root / "methods").glob("*.json")) == ["expert.json", "zero.json"]
    built.clear()
    again_kept = Kept(root)
    again = evaluate(tmp_path / "again", again_kept)  # a fresh directory, as the stage runner makes
    assert built == ["copy"]  # the finished methods are not rolled out again
    assert again_kept.seconds == sum(again["methods"][m]["seconds"] for m in ("expert", "zero")) > 0
    for m in ("expert", "zero", "copy"):
        assert again["methods"][m]["trials"] == whole["methods"][m]["trials"], m
        assert again["methods"][m]["rates"] == whole["methods"][m]["rates"], m
        assert again["methods"][m]["videos"] == whole["methods"][m]["videos"], m
        for v in whole["methods"][m]["videos"]:  # the kept clips are back where the report reads them
            a, b = np.load(tmp_path / "again" / v["file"]), np.load(tmp_path / "whole" / v["file"])
            assert np.array_equal(a["frames"], b["frames"]), v["file"]
    built.clear()
    evaluate(tmp_path / "elsewhere", Kept(root, device="cuda:0"))  # made on another device: not taken
    assert built == ["expert", "zero", "copy"]
