import numpy as np
import pytest

from ravla.evaluate.alignment import pair_accuracy
from ravla.evaluate.metrics import Trial, rates, summary_stats, wilson


def test_wilson_matches_reference_values():
    # reference values of the Wilson score interval (z = 1.96)
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson(0, 12)
    assert lo == 0.0 and hi == pytest.approx(0.2425, abs=1e-4)
    lo, hi = wilson(12, 12)
    assert hi == 1.0 and lo == pytest.approx(0.7575, abs=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)


def test_rates_per_task_group_and_average():
    trials = [Trial("a", s, s < 3, s < 4, 10, 2) for s in range(4)] + [
        Trial("b", s, s == 0, False, 10, 2) for s in range(4)
    ]
    r = rates(trials, ["a", "b"], {"ab": ["a", "b"], "only-b": ["b"]})
    assert r["tasks"]["a"]["success"]["rate"] == 0.75
    assert r["tasks"]["a"]["subgoal"]["rate"] == 1.0
    assert r["tasks"]["b"]["subgoal"]["rate"] == 0.25  # a success counts as its sub-goal reached
    assert r["average"]["success"]["rate"] == pytest.approx(0.5)
    assert r["average"]["success"]["trials"] == 8 and r["average"]["success"]["successes"] == 4
    assert r["groups"]["only-b"]["success"]["rate"] == 0.25
    lo, hi = r["tasks"]["a"]["success"]["ci95"]
    assert lo < 0.75 < hi


def test_the_average_leaves_out_in_distribution_tasks():
    trials = [Trial("held", s, s < 1, False, 10, 2) for s in range(4)] + [
        Trial("trained", s, True, True, 10, 2) for s in range(4)
    ]
    r = rates(trials, ["held", "trained"], {"in-distribution": ["trained"]}, average=["held"])
    assert r["average"]["success"]["rate"] == 0.25 and r["average"]["success"]["trials"] == 4
    assert r["tasks"]["trained"]["success"]["rate"] == 1.0
    assert r["groups"]["in-distribution"]["success"]["rate"] == 1.0


def test_summary_stats_quantiles():
    s = summary_stats(list(range(11)))
    assert s["median"] == 5 and s["p10"] == 1 and s["p90"] == 9 and s["n"] == 11
    assert summary_stats([]) == {"n": 0}


def test_alignment_accuracy_perfect_for_phase_keys_and_low_for_shuffled():
    rng = np.random.default_rng(0)
    # two demos of one motion at different speeds: a ramp then a plateau
    ta, tb = 64, 80
    a = np.stack([np.minimum(np.arange(ta) / 40, 1.0), np.zeros(ta)], 1)
    b = np.stack([np.minimum(np.arange(tb) / 50, 1.0), np.zeros(tb)], 1)
    sa, sb = np.arange(0, ta, 4), np.arange(0, tb, 4)

    # keys that encode the phase of the motion (what an action-aware retriever learns)
    def phase(acts, s):
        return np.stack([np.cos(acts[s, 0] * 3), np.sin(acts[s, 0] * 3), (s / len(acts))], 1)

    ok, n = pair_accuracy(phase(a, sa), phase(b, sb), a, b, sa, sb)
    assert n == len(sa) and ok / n > 0.8
    keys_b = phase(b, sb)[rng.permutation(len(sb))]
    bad, _ = pair_accuracy(phase(a, sa), keys_b, a, b, sa, sb)
    assert bad < ok


def test_buffer_alignment_reports_accuracy_and_chance():
    from ravla.evaluate.alignment import KeyedSegments, buffer_alignment

    ta = 64
    acts = {
        0: np.stack([np.minimum(np.arange(ta) / 40, 1.0), np.zeros(ta)], 1),
        1: np.stack([np.minimum(np.arange(ta + 16) / 50, 1.0), np.zeros(ta + 16)], 1),
    }
    rows = []
    for e, a in acts.items():
        for t in range(0, len(a), 4):
            rows.append((e, t, [np.cos(a[t, 0] * 3), np.sin(a[t, 0] * 3), t / len(a)]))
    buf = KeyedSegments(
        keys=np.array([r[2] for r in rows], np.float32),
        episode=np.array([r[0] for r in rows]),
        t=np.array([r[1] for r in rows]),
        task=np.array(["x"] * len(rows)),
    )
    out = buffer_alignment(buf, acts, ["x", "absent"])
    assert out["tasks"]["x"]["pairs"] == 2 and "absent" not in out["tasks"]
    assert out["accuracy"] > 0.8 and 0 < out["chance"] < 0.3


def test_weight_stats_report_the_share_below_half_and_at_the_cap():
    from ravla.evaluate.metrics import weight_stats

    s = weight_stats([0.2, 0.3, 0.4, 0.95, 0.95], cap=0.95)
    assert s["n"] == 5 and abs(s["mean"] - 0.56) < 1e-9
    assert s["below_half"] == 0.6 and s["at_cap"] == 0.4 and s["cap"] == 0.95
    assert weight_stats([], cap=0.95) == {"n": 0}
    assert weight_stats([0.9], cap=None)["at_cap"] == 0.0
