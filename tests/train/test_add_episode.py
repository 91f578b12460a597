"""A demonstration added to a running policy is retrievable at once: no restart, no retraining."""

from __future__ import annotations

import numpy as np
import pytest
import ur5e_demos

from ravla.embodiment import SEED_BASE
from ravla.errors import RavlaError
from ravla.policy.load import load_policy


def first_obs(ep):
    return {
        "images": {c: ep.image(c)[0] for c in ep.cameras},
        "state": ep.data["state"][0],
        "instruction": ep.meta.instruction,
    }


@pytest.mark.slow
def test_added_demo_is_retrieved_by_the_next_query(ur5e_run):
    store, emb = ur5e_run["store"], ur5e_run["emb"]
    policy = load_policy(store, "ra-vla", tasks=["close-drawer"])  # the buffer holds one task only
    before = len(policy.rows)
    demo = ur5e_demos.demo(emb, "stack-box", SEED_BASE["context"] + 77, "context")
    assert demo is not None
    obs = first_obs(demo)
    assert policy.infer(obs)["segment_tasks"] == ["close-drawer"]  # nothing else to retrieve yet
    weights = {k: v.clone() for k, v in policy.head.state_dict().items()}
    added = policy.add_episode(demo)
    n = added["segments_added"]
    assert n == len(range(0, len(demo), 4)) and added["buffer_segments"] == before + n
    assert policy.metadata()["buffer_segments"] == before + n
    out = policy.infer(obs)
    # the query is the added demo's own first observation: its first segment matches exactly
    assert out["segment_tasks"] == ["stack-box"] and out["segment_ids"][0] == added["rows"][0]
    assert out["segment_t"][0] == 0 and out["scores"][0] == pytest.approx(1.0, abs=1e-4)
    assert all((weights[k] == v).all() for k, v in policy.head.state_dict().items())  # no weight update
    # explicit context by the new rows works too (random context for S_ctx includes them)
    assert list(policy.infer(obs, context=[added["rows"][3]])["segment_ids"]) == [added["rows"][3]]


@pytest.mark.slow
def test_evaluation_wrapper_sees_demos_added_after_wrapping(ur5e_run):
    from ravla.evaluate.adapter import adapt

    store, emb = ur5e_run["store"], ur5e_run["emb"]
    policy = load_policy(store, "ra-vla", tasks=["close-drawer"])
    wrapped = adapt(policy)
    before = wrapped.buffer_size()
    demo = ur5e_demos.demo(emb, "stack-box", SEED_BASE["context"] + 79, "context")
    added = policy.add_episode(demo)
    assert wrapped.buffer_size() == before + added["segments_added"]
    pos = wrapped.retrieve(first_obs(demo))  # positions in the grown buffer, not a KeyError
    assert list(pos) == [before]  # the added demo's first segment, right after the old rows
    a = wrapped.act_with(first_obs(demo), pos, seed=3)
    assert a.shape == (16, 7) and np.isfinite(a).all()


@pytest.mark.slow
def test_bad_demo_is_refused_and_the_buffer_is_unchanged(ur5e_run):
    store, emb = ur5e_run["store"], ur5e_run["emb"]
    policy = load_policy(store, "ra-vla")
    before = len(policy.rows)
    demo = ur5e_demos.demo(emb, "stack-box", SEED_BASE["context"] + 78, "context")
    demo.data["action"][2, 0] = np.nan
    with pytest.raises(RavlaError, match="NaN/inf at step 2"):
        policy.add_episode(demo)
    assert len(policy.rows) == before and len(policy.table) == before
    with pytest.raises(RavlaError, match="retrieves no context"):
        load_policy(store, "vanilla").add_episode(demo)


@pytest.mark.slow
def test_served_real_policy_takes_a_demo_over_the_wire(ur5e_run):
    from ravla.serve.client import PolicyClient
    from ravla.serve.server import PolicyServer

    store, emb = ur5e_run["store"], ur5e_run["emb"]
    policy = load_policy(store, "ra-vla", tasks=["close-drawer"])
    demo = ur5e_demos.demo(emb, "stack-box", SEED_BASE["context"] + 79, "context")
    obs = first_obs(demo)
    in_process = policy.infer(obs)["actions"]
    policy.reset()
    with PolicyServer(policy, host="127.0.0.1", port=0) as server, PolicyClient(server.url) as client:
        meta = client.metadata()
        assert meta["method"] == "ra-vla" and meta["horizon"] == 16 and meta["spec_hash"]
        first = client.infer(obs)
        np.testing.assert_allclose(first["actions"], in_process, atol=1e-5)  # the wire changes nothing
        assert first["segment_tasks"] == ["close-drawer"]
        added = client.add_demo(demo)
        after = client.infer(obs)
    assert after["segment_tasks"] == ["stack-box"] and int(after["segment_ids"][0]) == added["rows"][0]
