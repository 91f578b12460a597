"""The real policy (tiny backbone, DiT head, trained a few steps on the toy world) served over loopback,
in the quick loop: the wire changes nothing, and the screens hold for it as for the numpy stand-in."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
import toy_world as tw  # noqa: E402  (small structured demonstrations, no simulator)

from ravla.errors import RavlaError  # noqa: E402
from ravla.serve.client import PolicyClient  # noqa: E402
from ravla.serve.server import PolicyServer  # noqa: E402

pytestmark = pytest.mark.timeout(120)


def obs_of(ep, t: int = 0) -> dict:
    return {
        "images": {c: ep.image(c)[t] for c in ep.cameras},
        "state": ep.data["state"][t].copy(),
        "instruction": ep.meta.instruction,
    }


def test_the_real_policy_over_the_wire(trained):
    from ravla.policy.load import load_policy

    policy = load_policy(trained, "ra-vla")
    demo = tw.demo("visit-two", 10_000)
    want = policy.infer(obs_of(demo))["actions"]
    policy.reset()
    with PolicyServer(policy, port=0) as s, PolicyClient(s.url) as c:
        meta = c.metadata()
        assert meta["method"] == "ra-vla" and meta["server"]["max_request_bytes"] < 64 * 2**20
        got = c.infer(obs_of(demo))
        np.testing.assert_allclose(got["actions"], want, atol=1e-5)  # the wire changes nothing
        huge = obs_of(demo)
        huge["state"][0] = 3e38
        with pytest.raises(RavlaError, match="standard deviations"):
            c.infer(huge)
        with pytest.raises(RavlaError, match="1025 bytes"):
            c.infer({**obs_of(demo), "instruction": "x" * 1025})
        short = tw.demo("pick-center", 5)
        short.data = {k: v[:3] for k, v in short.data.items()}
        with pytest.raises(RavlaError, match="at least one segment horizon"):
            c.add_demo(short)
        new = c.add_demo(tw.demo("pick-center", 5))  # a task this buffer never held
        assert new["unknown_task"] is True and new["segments_added"] > 0
        assert c.add_demo(tw.demo("visit-two", 10_005))["unknown_task"] is False


def test_the_real_policy_with_the_screen_off_answers_an_error_not_nan(trained):
    from ravla.policy.load import load_policy

    policy = load_policy(trained, "ra-vla")
    demo = tw.demo("visit-two", 10_000)
    huge = obs_of(demo)
    huge["state"][:] = 3e38
    with PolicyServer(policy, port=0, max_sigma=None) as s, PolicyClient(s.url) as c:
        with pytest.raises(RavlaError, match="non-finite action chunk"):
            c.infer(huge)
        assert np.isfinite(c.infer(obs_of(demo))["actions"]).all()
