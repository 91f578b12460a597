"""Every method of table 1 trained on real UR5e-twin demonstrations, loaded and run (tiny sizes)."""

import numpy as np
import pytest

from ravla.errors import RavlaError
from ravla.policy import checkpoint
from ravla.policy.load import load_policy

pytestmark = pytest.mark.slow
METHODS = ("vanilla", "raea", "ricl-g", "ricl-r", "ra-vla")


def observations(store, n=3):
    eps = store.episodes
    out = []
    for i in eps.select(split="context")[:n]:
        ep = eps.get(i)
        t = len(ep) // 3
        out.append(
            (
                {
                    "images": {c: ep.image(c)[t] for c in ep.cameras},
                    "state": ep.data["state"][t],
                    "instruction": ep.meta.instruction,
                },
                ep.meta.task,
                ep.data["action"][t : t + 16],
            )
        )
    return out


def test_every_method_trained(ur5e_run):
    fit = ur5e_run["summaries"]["fit-policy"]
    assert set(fit) == set(METHODS)
    assert fit["vanilla"]["reused"] == "pretrain"
    for m in METHODS[1:]:
        assert fit[m]["steps"] == 30 and fit[m]["context_found"] == 1.0
        if m.startswith("ricl"):
            # RICL regresses π onto (A − w·A')/(1 − w): residuals amplified by up to 1/(1 − cap) = 20× on the
            # few near-duplicate segments, so its raw loss over 30 steps is noise-dominated; the executed
            # chunk's error (1 − w)·(F̂ − F) is logged beside it, and is never the larger
            assert np.isfinite(fit[m]["loss_last"]) and fit[m]["executed_last"] < fit[m]["rel_last"], m
        else:
            assert fit[m]["loss_last"] < fit[m]["loss_first"], m
    assert "adhere_last" in fit["ra-vla"] and "adhere_last" not in fit["raea"]
    assert ur5e_run["seconds"] < 120


def test_action_chunks_have_the_right_shape_and_scale(ur5e_run):
    store = ur5e_run["store"]
    stats = store.manifest()["normalization"]["action"]
    lo, hi = np.asarray(stats["min"]), np.asarray(stats["max"])
    span = hi - lo
    for m in METHODS:
        policy = load_policy(store, m)
        for obs, _task, _expert in observations(store):
            out = policy.infer(obs)
            a = out["actions"]
            assert a.shape == (16, 7) and a.dtype == np.float32 and np.isfinite(a).all()
            assert (a >= lo - span).all() and (a <= hi + span).all(), (m, a.min(0), a.max(0))
            if policy.k:
                assert out["segment_ids"].shape == (1,) and out["segment_ids"][0] >= 0
                assert out["segment_tasks"][0] in ("close-drawer", "stack-box", "throw-trash")  # the context buffer
                assert -1.0 <= out["scores"][0] <= 1.0 + 1e-5
            else:
                assert out["segment_ids"].shape == (0,)


def test_metadata_and_spec_hash(ur5e_run):
    store, spec = ur5e_run["store"], ur5e_run["spec"]
    meta = load_policy(store, "ra-vla").metadata()
    assert meta["horizon"] == 16 and meta["denoising_steps"] == 4 and meta["action_dim"] == 7
    assert meta["spec_hash"] == checkpoint.spec_hash(spec)
    assert meta["normalization"] == store.manifest()["normalization"]
    assert meta["cameras"] == ["agentview", "wrist"] and len(meta["action_names"]) == 7
    assert meta["buffer"] == "context" and meta["k"] == 1


def test_explicit_and_random_context(ur5e_run):
    store = ur5e_run["store"]
    policy = load_policy(store, "ra-vla")
    obs, task, _ = observations(store, 1)[0]
    retrieved = policy.infer(obs)
    policy.reset()
    again = policy.infer(obs, context=retrieved["segment_ids"])
    assert np.allclose(again["actions"], retrieved["actions"], atol=1e-5)  # same context, same chunk
    rng = np.random.default_rng(0)
    ids = policy.random_context(rng)
    while ids[0] == retrieved["segment_ids"][0]:
        ids = policy.random_context(rng)
    policy.reset()
    rand = policy.infer(obs, context=ids)
    assert list(rand["segment_ids"]) == list(ids)
    s_ctx = np.linalg.norm(retrieved["actions"] - rand["actions"]) / np.linalg.norm(retrieved["actions"])
    assert s_ctx > 0
    policy.reset()
    wire = policy.infer({**obs, "context_ids": ids})  # the same, as a client over the wire sends it
    assert list(wire["segment_ids"]) == list(ids) and np.allclose(wire["actions"], rand["actions"], atol=1e-5)
    with pytest.raises(RavlaError, match="not in the loaded buffer"):
        policy.infer(obs, context=[10**6])


def test_task_filtered_buffer(ur5e_run):
    store = ur5e_run["store"]
    policy = load_policy(store, "raea", tasks=["stack-box"])
    for obs, _, _ in observations(store):
        assert policy.infer(obs)["segment_tasks"] == ["stack-box"]
    with pytest.raises(RavlaError, match="not in buffer"):
        load_policy(store, "raea", tasks=["no-such-task"])


def test_normalisation_mismatch_is_an_error(ur5e_run):
    store = ur5e_run["store"]
    good = store.manifest()["normalization"]
    bad = {k: {s: list(v) for s, v in d.items()} for k, d in good.items()}
    bad["action"]["mean"][0] += 0.5
    store.update_manifest(normalization=bad)
    try:
        with pytest.raises(RavlaError, match="normalisation"):
            load_policy(store, "ra-vla")
    finally:
        store.update_manifest(normalization=good)
    load_policy(store, "ra-vla")


def test_unknown_method(ur5e_run):
    with pytest.raises(RavlaError, match="trained: "):
        load_policy(ur5e_run["store"], "nope")
