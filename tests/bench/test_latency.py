"""``ravla bench latency`` times the whole chunk: the backbone's input grows with K for the schemes that
prompt it (concat, ricl), pairwise's memory per layer does not."""

import torch

from ravla.bench.latency import measure

torch.set_num_threads(1)


def test_every_scheme_is_timed_with_the_backbone_in_the_chunk():
    res = measure([1, 2], runs=1, warmup=0, threads=1, hidden=32, layers=4, heads=2, image_size=32, state_dim=3,
                  action_dim=2, horizon=16, steps=2)
    rows = {(r["scheme"], r["k"]): r for r in res["rows"]}
    assert set(rows) == {("none", 0), ("pairwise", 1), ("pairwise", 2), ("concat", 1), ("concat", 2),
                         ("ricl", 1), ("ricl", 2)}
    n = res["setup"]["obs_tokens"]
    seg = n + 1 + 16
    for scheme in ("concat", "ricl"):  # H_t = f(V_t, L, D_ret): the backbone reads K more segments
        assert [rows[(scheme, k)]["backbone_tokens"] for k in (1, 2)] == [n + seg, n + 2 * seg]
    assert rows[("pairwise", 1)]["backbone_tokens"] == rows[("pairwise", 2)]["backbone_tokens"] == n
    assert rows[("pairwise", 1)]["memory_per_layer"] == rows[("pairwise", 2)]["memory_per_layer"] == n + seg
    assert all(r["median_ms"] > 0 for r in res["rows"]) and res["params"]["backbone"] > 0
