"""The grounding hooks and the heads group moved behaviour, they did not change it (issue 17 items 3–4).

tests/policy/data/behaviour-before-hooks.json was recorded on main (7bfa274) before the move, by the
same tiny compose as here: the memory store, a trained action-aware retriever (InfoNCE with its τ),
every grounding kind with and without adherence, both priors and a noisy one; then two chunks per
method from the loaded policy. The same numbers must come out now: the fit-policy and fit-retriever
losses, RICL's fitted distance scale and weights, and every action chunk (within float32 drift).

Tolerance: the same code drifts by up to ~1e-5 relative when the libraries under it change (a
clean install on 2026-12-18 — numpy 2.4.6, transformers 5.27.1 for the MiniLM instruction
embeddings — gave 8e-6 relative on the retriever's loss and 2.8e-6 absolute on one chunk entry
against the recording); a moved behaviour (another prior, weight or target) differs by 1e-2 and
more. So numbers must agree to RTOL relative / ATOL absolute."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ravla.policy.load import load_policy
from ravla.testing import ToyEmbodiment, as_kind, tiny_compose, tiny_spec
from ravla.testing.compose import EMBODIMENT

torch.set_num_threads(1)
RTOL, ATOL = 1e-4, 1e-5  # float32 drift across library builds (module docstring)

BEFORE = json.loads((Path(__file__).parent / "data" / "behaviour-before-hooks.json").read_text())
METHODS = [
    {"name": "vanilla", "grounding": {"kind": "none"}},
    {"name": "vanilla-adh", "grounding": {"kind": "none"}, "adherence": {}},
    {"name": "ra-vla", "grounding": {"kind": "pairwise", "k": 2}, "adherence": {}},
    {"name": "ra-vla-gauss", "grounding": {"kind": "pairwise"}, "prior": {"kind": "gaussian"}},
    {"name": "ra-vla-noise", "grounding": {"kind": "pairwise"}, "prior": {"kind": "retrieved-mean", "noise": 0.3}},
    {"name": "raea", "grounding": {"kind": "concat", "k": 2}, "adherence": {}},
    {"name": "raea-head", "grounding": {"kind": "concat", "route": "head"}},
    {"name": "ricl-g", "grounding": {"kind": "ricl"}},
    {"name": "ricl-r", "grounding": {"kind": "ricl", "lambda_w": 0.2}, "prior": {"kind": "retrieved-mean"}},
    {"name": "replay", "grounding": {"kind": "replay"}},
]


@pytest.fixture(scope="module")
def now():
    spec = tiny_spec(methods=METHODS, retriever={"kind": "action-aware", "hidden": 16, "heads": 2, "intermediate": 32})
    run = tiny_compose(spec, until="fit-policy")
    obs = run.embodiment.make_env("reach-up", 100_000).reset()
    chunks = {}
    with as_kind("embodiments", ToyEmbodiment, EMBODIMENT):
        for m in METHODS:
            policy = load_policy(run.store, m["name"], device="cpu", threads=1)
            first, second = policy.infer(obs), policy.infer(obs)
            chunks[m["name"]] = {
                "a1": first["actions"],
                "a2": second["actions"],
                "w": first["weight"],
                "d": first["distance"],
                "ids": first["segment_ids"].tolist(),
            }
    return run, chunks


def test_the_recording_covers_every_method():
    assert sorted(BEFORE["infer"]) == sorted(m["name"] for m in METHODS)


@pytest.mark.parametrize("method", [m["name"] for m in METHODS])
def test_a_method_executes_the_same_chunks(now, method):
    _, chunks = now
    got, want = chunks[method], BEFORE["infer"][method]
    np.testing.assert_allclose(got["a1"], np.asarray(want["a1"], np.float32), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(got["a2"], np.asarray(want["a2"], np.float32), rtol=RTOL, atol=ATOL)
    assert got["ids"] == want["ids"]
    np.testing.assert_allclose([got["w"], got["d"]], [want["w"], want["d"]], rtol=RTOL, atol=ATOL)  # NaN == NaN


@pytest.mark.parametrize("method", [m["name"] for m in METHODS])
def test_a_method_trains_to_the_same_losses(now, method):
    run, _ = now
    got, want = run.summaries["fit-policy"][method], BEFORE["fit_policy"][method]
    for key, value in want.items():
        _same(json.loads(json.dumps(got.get(key))), value, f"{method}.{key}")


def test_the_retriever_trains_to_the_same_loss(now):
    run, _ = now
    for rid, want in BEFORE["fit_retriever"].items():
        got = run.summaries["fit-retriever"][rid]
        _same({k: got.get(k) for k in want}, want, rid)


def _same(got, want, where):
    """Equal structure; numbers within RTOL / ATOL."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), where
        for k in want:
            _same(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _same(g, w, f"{where}[{i}]")
    elif isinstance(want, float):
        assert got == pytest.approx(want, rel=RTOL, abs=ATOL), where
    else:
        assert got == want, where
