"""Closed-loop retrieval records: counts, shares and lags per fifth, outcome and task; folds merge exactly."""

import math

import pytest

from ravla.evaluate.closed_loop import Retrieval, Trace, merge, summarise

NAN = float("nan")


def _traces():
    a = Trace(
        "x",
        100,
        True,
        [
            Retrieval(0, True, 0, 1.0),
            Retrieval(20, True, 30, 3.0),  # |30 - 20| = 10 steps off
            Retrieval(40, False, 5, 5.0),  # another task: no lag
            Retrieval(80, True, 70, NAN),  # no distance known
        ],
    )
    b = Trace("y", 100, False, [Retrieval(0, False, 0, 2.0), Retrieval(50, False, -1, 2.0)])
    empty = Trace("y", 100, False, [])  # a policy that retrieved nothing in this trial
    return [a, b, empty]


def test_summarise_counts_shares_lags_and_fifths():
    s = summarise(_traces())
    assert s["chunks"] == 6 and s["same_task"] == pytest.approx(3 / 6)
    assert s["trials"] == 2 and s["first_chunk_same_task"] == pytest.approx(0.5)
    assert s["abs_lag"] == pytest.approx((0 + 10 + 10) / 3) and s["lagged"] == 3
    assert s["distance"] == pytest.approx((1 + 3 + 5 + 2 + 2) / 5) and s["measured"] == 5
    fifths = s["by_fifth"]
    assert [f["chunks"] for f in fifths] == [2, 1, 2, 0, 1]
    assert fifths[0]["same_task"] == pytest.approx(0.5) and fifths[0]["abs_lag"] == 0
    assert fifths[1]["abs_lag"] == pytest.approx(10)
    assert fifths[2]["same_task"] == 0 and fifths[2]["abs_lag"] is None
    assert fifths[3]["same_task"] is None
    assert s["by_outcome"]["success"]["same_task"] == pytest.approx(3 / 4)
    assert s["by_outcome"]["failure"]["same_task"] == 0
    assert s["tasks"]["x"]["first_chunk_same_task"] == 1.0 and s["tasks"]["y"]["first_chunk_same_task"] == 0.0
    assert s["tasks"]["y"]["trials"] == 1  # the trial without retrievals is not counted


def test_step_at_the_budget_falls_in_the_last_fifth():
    s = summarise([Trace("x", 10, False, [Retrieval(10, True, 0, 0.0), Retrieval(9, True, 0, 0.0)])])
    assert [f["chunks"] for f in s["by_fifth"]] == [0, 0, 0, 0, 2]


def test_nothing_retrieved_gives_none():
    assert summarise([Trace("x", 10, True, [])]) is None
    assert merge([None, None]) is None


def test_folds_merge_as_one_summary():
    a, b, empty = _traces()
    whole = summarise([a, Trace("y [fold 2]", b.budget, b.success, b.retrievals), empty])
    merged = merge([summarise([a]), None, summarise([b, empty])], [{}, {}, {"y": "y [fold 2]"}])

    def same(u, v):
        if isinstance(u, dict):
            assert set(u) == set(v)
            for k in u:
                same(u[k], v[k])
        elif isinstance(u, list):
            assert len(u) == len(v)
            for x, y in zip(u, v, strict=True):
                same(x, y)
        elif isinstance(u, float) and not math.isnan(u):
            assert u == pytest.approx(v)
        else:
            assert u == v

    same(whole, merged)
