"""The executed chunk against the top-1 retrieved chunk: what the policy reports per step, what a
rollout keeps per chunk, and how the closed-loop record averages it (0 for replay, a head's own
offset otherwise)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ravla.evaluate.closed_loop import Retrieval, Trace, merge, summarise
from ravla.evaluate.rollout import _executed_deviation, rollout
from ravla.policy.load import load_policy
from ravla.testing import ToyEmbodiment, as_kind, tiny_compose, tiny_spec
from ravla.testing.compose import EMBODIMENT

torch.set_num_threads(1)
METHODS = [
    {"name": "vanilla", "grounding": {"kind": "none"}},
    {"name": "ra-vla", "grounding": {"kind": "pairwise"}},
    {"name": "replay", "grounding": {"kind": "replay"}},
]


@pytest.fixture(scope="module")
def run():
    return tiny_compose(tiny_spec(methods=METHODS), until="fit-policy")


def _policy(run, name):
    with as_kind("embodiments", ToyEmbodiment, EMBODIMENT):
        return load_policy(run.store, name, device="cpu", threads=1)


def test_the_policy_reports_its_distance_to_the_retrieved_chunk(run):
    obs = run.embodiment.make_env("reach-up", 100_000).reset()
    head = _policy(run, "ra-vla")
    out = head.infer(obs)
    local = int(np.flatnonzero(head.rows == out["segment_ids"][0])[0])
    retrieved = head.table.chunks[local]  # normalised units
    mask = head.table.mask[local].numpy()
    want = (head.norm_a(torch.as_tensor(out["actions"])[None])[0] - retrieved).norm(dim=-1).numpy()
    got = out["deviation"]
    assert got.shape == (out["actions"].shape[0],)
    np.testing.assert_allclose(got[mask], want[mask], rtol=1e-4, atol=1e-4)
    assert np.isnan(got[~mask]).all()
    assert np.nanmean(got) > 1e-3  # an untrained head does not copy the chunk

    copy = _policy(run, "replay").infer(obs)
    assert np.nanmax(copy["deviation"]) == pytest.approx(0.0, abs=1e-6)
    assert "deviation" not in _policy(run, "vanilla").infer(obs)


def test_a_rollout_keeps_the_mean_over_the_executed_steps(run):
    assert _executed_deviation(np.array([1.0, 3.0, 100.0]), 2) == pytest.approx(2.0)
    assert _executed_deviation(np.array([1.0, np.nan, 100.0]), 2) == pytest.approx(1.0)
    assert math.isnan(_executed_deviation(np.array([np.nan, np.nan]), 2))
    assert math.isnan(_executed_deviation(None, 2))

    means = {}
    for name in ("ra-vla", "replay"):
        policy = _policy(run, name)
        result = rollout(run.embodiment.make_env("reach-up", 100_000), policy, seed=100_000, replan_every=4)
        devs = [r.deviation for r in result.retrievals]
        assert devs and all(np.isfinite(devs))
        means[name] = summarise([Trace("reach-up", result.budget, result.trial.success, result.retrievals)])
    assert means["replay"]["deviation"] == pytest.approx(0.0, abs=1e-6)
    assert means["ra-vla"]["deviation"] > 1e-3
    assert means["ra-vla"]["deviated"] == means["ra-vla"]["chunks"]


def test_the_record_averages_deviation_by_count_and_merges_exactly():
    a = Trace("x", 100, True, [Retrieval(0, True, 0, 1.0, 0.5), Retrieval(50, True, 40, 1.0, 1.5)])
    b = Trace("y", 100, False, [Retrieval(0, False, 0, 1.0, 3.0), Retrieval(90, False, 0, 1.0)])  # NaN: unknown
    s = summarise([a, b])
    assert s["deviation"] == pytest.approx((0.5 + 1.5 + 3.0) / 3) and s["deviated"] == 3
    assert s["by_outcome"]["success"]["deviation"] == pytest.approx(1.0)
    assert s["by_outcome"]["failure"]["deviation"] == pytest.approx(3.0)
    assert s["by_fifth"][0]["deviation"] == pytest.approx(1.75) and s["by_fifth"][4]["deviation"] is None
    m = merge([summarise([a]), summarise([b])])
    assert m["deviation"] == pytest.approx(s["deviation"]) and m["deviated"] == 3
    assert m["by_fifth"][2]["deviation"] == pytest.approx(1.5)


def test_the_report_tables_deviation_only_for_methods_that_measured_it():
    from ravla.evaluate.report import deviation_table

    s = summarise([Trace("x", 100, True, [Retrieval(0, True, 0, 1.0, 0.25)])])
    none = summarise([Trace("x", 100, True, [Retrieval(0, True, 0, 1.0)])])
    table = deviation_table({"methods": {"ra-vla": {"retrieval_over_time": s}, "raea": {"retrieval_over_time": none}}})
    assert table is not None and "ra-vla" in table and "0.250" in table and "raea" not in table
    assert deviation_table({"methods": {"raea": {"retrieval_over_time": none}}}) is None
