"""``ravla bench latency`` times the whole chunk: the backbone's input grows with K for the schemes that
prompt it (concat, ricl), pairwise's memory per layer does not."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ravla.bench.latency import measure, within

torch.set_num_threads(1)


def test_every_scheme_is_timed_with_the_backbone_in_the_chunk():
    res = measure(
        [1, 2],
        runs=1,
        warmup=0,
        threads=1,
        hidden=32,
        layers=4,
        heads=2,
        image_size=32,
        state_dim=3,
        action_dim=2,
        horizon=16,
        steps=2,
    )
    rows = {(r["scheme"], r["k"]): r for r in res["rows"]}
    assert set(rows) == {
        ("none", 0),
        ("pairwise", 1),
        ("pairwise", 2),
        ("concat", 1),
        ("concat", 2),
        ("ricl", 1),
        ("ricl", 2),
    }
    n = res["setup"]["obs_tokens"]
    seg = n + 1 + 16
    for scheme in ("concat", "ricl"):  # H_t = f(V_t, L, D_ret): the backbone reads K more segments
        assert [rows[(scheme, k)]["backbone_tokens"] for k in (1, 2)] == [n + seg, n + 2 * seg]
    assert rows[("pairwise", 1)]["backbone_tokens"] == rows[("pairwise", 2)]["backbone_tokens"] == n
    assert rows[("pairwise", 1)]["memory_per_layer"] == rows[("pairwise", 2)]["memory_per_layer"] == n + seg
    assert all(r["median_ms"] > 0 for r in res["rows"]) and res["params"]["backbone"] > 0


def test_flat_in_k_is_two_sided():
    # the old check was median(K=8) <= 1.1 * median(K=1): a chunk twice as fast at K=8 passed as "flat"
    assert within(1.0) and within(1.09) and within(0.91) and within(1.1) and within(0.9)
    assert not within(1.11) and not within(0.89) and not within(0.5) and not within(2.0)
    assert within(0.8, 0.25) and not within(0.7, 0.25)


@pytest.mark.slow
def test_the_bench_prints_and_records_the_two_sided_verdict(tmp_path):
    import re

    out = tmp_path / "latency.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ravla",
            "bench",
            "latency",
            "--runs",
            "2",
            "--warmup",
            "0",
            "--hidden",
            "32",
            "--layers",
            "2",
            "--heads",
            "2",
            "--image-size",
            "32",
            "--ks",
            "1,2",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(out.read_text())["mode"] == "synthetic"
    assert "synthetic (untrained model, random weights)" in " ".join(r.stdout.split()), r.stdout
    got = json.loads(out.read_text())["pairwise_flat"]
    assert got["within"] == within(got["ratio"]) and got["tolerance"] == 0.1
    verdict = "within" if got["within"] else "NOT within"
    assert re.search(rf"pairwise K=2 / K=1: {got['ratio']:.3f} \({verdict} ±10% of 1\)", r.stdout), r.stdout


@pytest.fixture(scope="module")
def trained_store(tmp_path_factory):
    """A zarr store on disk whose vanilla, ra-vla and raea are trained a few steps (tests/policy/artifact_world)."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "policy"))
    import artifact_world as aw

    root = tmp_path_factory.mktemp("latency")
    aw.run(aw.make_store(root), aw.spec())
    return root / "toy"


def bench_latency(*args):
    return subprocess.run(
        [sys.executable, "-m", "ravla", "bench", "latency", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
def test_a_stores_trained_policy_is_timed_whole_on_a_real_observation(trained_store, tmp_path):
    out = tmp_path / "latency.json"
    r = bench_latency(trained_store, "--method", "ra-vla", "--runs", "3", "--warmup", "1", "--json", out)
    assert r.returncode == 0, r.stderr[-2000:]  # was "Got unexpected extra argument"
    res = json.loads(out.read_text())
    assert res["mode"] == "trained" and [row["method"] for row in res["rows"]] == ["ra-vla"]
    (row,) = res["rows"]
    parts = {part["part"]: part for part in row["parts"]}
    whole, retrieval = parts["whole chunk (policy.infer)"], parts["retrieval (key, top-K, gather)"]
    assert 0 < retrieval["median_ms"] < whole["median_ms"]  # retrieval is inside the chunk, not all of it
    assert row["k"] == 1 and row["buffer_segments"] > 0 and row["grounding"] == "pairwise"
    s = res["setup"]
    assert s["runs"] == 3 and s["warmup"] == 1
    assert s["observation"]["split"] == "context" and s["observation"]["frame"] == 0  # a held-out demo's frame
    assert "trained policies of" in r.stdout and "ra-vla (pairwise)" in r.stdout, r.stdout
    assert "synthetic" not in r.stdout, r.stdout

    r = bench_latency(trained_store, "-m", "vanilla", "-m", "raea", "--runs", "2", "--warmup", "0", "--json", out)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {row["method"]: row for row in json.loads(out.read_text())["rows"]}
    assert [part["part"] for part in rows["vanilla"]["parts"]] == ["whole chunk (policy.infer)"]
    assert rows["vanilla"]["k"] == 0 and rows["raea"]["k"] == 1 and len(rows["raea"]["parts"]) == 3


@pytest.mark.slow
def test_a_store_without_its_method_or_with_synthetic_sizes_is_one_line_naming_the_trained(trained_store):
    for args, said in (
        ((), "which method? give one with --method"),
        (("--method", "ra_vla"), "no trained method 'ra_vla'"),
    ):
        r = bench_latency(trained_store, *args)
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert said in r.stderr and "trained in" in r.stderr and "ra-vla, raea, vanilla" in r.stderr, r.stderr
    r = bench_latency(trained_store, "--method", "ra-vla", "--hidden", "64")
    assert r.returncode == 2 and "sizes the synthetic model" in r.stderr and "--hidden" in r.stderr, r.stderr
    r = bench_latency("--method", "ra-vla")
    assert r.returncode == 2 and "needs STORE" in r.stderr, r.stderr


def test_the_synthetic_mode_says_it_is_synthetic_in_its_help():
    r = subprocess.run(
        [sys.executable, "-m", "ravla", "bench", "latency", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert r.returncode == 0 and "synthetic untrained model" in " ".join(r.stdout.split()), r.stdout
