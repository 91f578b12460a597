"""``ravla bench latency`` times the whole chunk: the backbone's input grows with K for the schemes that
prompt it (concat, ricl), pairwise's memory per layer does not."""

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
    import json
    import re
    import subprocess
    import sys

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
    got = json.loads(out.read_text())["pairwise_flat"]
    assert got["within"] == within(got["ratio"]) and got["tolerance"] == 0.1
    verdict = "within" if got["within"] else "NOT within"
    assert re.search(rf"pairwise K=2 / K=1: {got['ratio']:.3f} \({verdict} ±10% of 1\)", r.stdout), r.stdout
