"""Value screening: garbage that is finite (a state of 3e38, a demo of 1e30 actions) is refused against
the store's statistics, a chunk that is not finite is never an ``ok`` answer, and add_demo takes only
episodes shaped as the store's (keys, cameras, at least one segment horizon)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from nearest_policy import ACTION_DIM, CAMS, STATE_DIM, H, NearestPolicy, observation
from websockets.sync.client import connect

from ravla.data.episode import Episode, EpisodeMeta
from ravla.errors import RavlaError
from ravla.serve import protocol
from ravla.serve.client import PolicyClient
from ravla.serve.server import PolicyServer

pytestmark = pytest.mark.timeout(60)


def demo(T: int = 6, task: str = "close-drawer", action_scale: float = 1.0, cams=CAMS, **extra) -> Episode:
    rng = np.random.default_rng(3)
    data = {
        "action": (action_scale * rng.normal(size=(T, ACTION_DIM))).astype(np.float32),
        "state": rng.normal(size=(T, STATE_DIM)).astype(np.float32),
        **{f"image.{c}": np.zeros((T, 8, 8, 3), np.uint8) for c in cams},
        **extra,
    }
    return Episode(data, EpisodeMeta(task=task, instruction="close the drawer", source="teleop", split="context"))


def test_a_state_of_3e38_is_refused_with_one_clear_error(server, policy):
    obs = observation()
    obs["state"][4] = 3e38  # finite in float32; the real policy answered all-NaN chunks with ok: true
    with PolicyClient(server.url) as c:
        with pytest.raises(RavlaError, match=r"obs.state\[4\] = 3e\+38 is 3e\+38 standard deviations .* limit is 1000"):
            c.infer(obs)
        assert c.infer(observation())["actions"].shape == (H, ACTION_DIM)  # the connection goes on
    assert policy.calls == 1  # the model never saw it


def test_the_bound_in_standard_deviations_is_the_servers_option(policy):
    obs = observation(state=np.full(STATE_DIM, 5.0, np.float32))  # 5 sigma from the store's mean
    with PolicyServer(policy, port=0) as s, PolicyClient(s.url) as c:
        assert c.infer(obs)["actions"].shape == (H, ACTION_DIM)  # the default is generous
        assert c.metadata()["server"]["max_sigma"] == 1e3
    with PolicyServer(policy, port=0, max_sigma=3.0) as s, PolicyClient(s.url) as c:
        with pytest.raises(RavlaError, match="5 standard deviations .* the limit is 3"):
            c.infer(obs)


def test_an_add_demo_with_actions_of_1e30_is_refused_and_the_buffer_is_unchanged(server, policy):
    n = len(policy.keys)
    with PolicyClient(server.url) as c:
        with pytest.raises(RavlaError, match=r"episode.data.action\[0, \d\] = .*e\+30 is .* standard deviations"):
            c.add_demo(demo(action_scale=1e30))
        assert c.metadata()["buffer_segments"] == n
    assert len(policy.keys) == n


def test_a_non_finite_chunk_is_an_error_answer_never_ok(tmp_path):
    broken = NearestPolicy(scale=float("inf"))  # every stored chunk is +-inf: what the model would return
    with PolicyServer(broken, port=0) as s, connect(s.url) as ws:
        ws.recv(timeout=5)
        ws.send(protocol.pack({"type": "infer", "id": 1, "obs": observation()}))
        answer = protocol.unpack(ws.recv(timeout=5))
    assert answer["ok"] is False and "result" not in answer
    assert "non-finite action chunk" in answer["error"] and f"{H * ACTION_DIM} of {H * ACTION_DIM}" in answer["error"]


@pytest.mark.parametrize(
    "episode, why",
    [
        (demo(T=1), r"1 step\(s\); a demonstration needs at least one segment horizon \(4 steps\)"),
        (demo(T=H - 1), r"3 step\(s\)"),
        (demo(joints=np.zeros((6, 6), np.float32)), "extra joints"),
        (demo(cams=(*CAMS, "side")), "extra image.side"),
        (demo(cams=CAMS[:1]), "missing image.wrist"),
    ],
)
def test_add_demo_takes_only_episodes_shaped_as_the_stores(server, policy, episode, why):
    n = len(policy.keys)
    with PolicyClient(server.url) as c, pytest.raises(RavlaError, match=why):
        c.add_demo(episode)
    assert len(policy.keys) == n


def test_a_demo_of_a_task_the_buffer_never_held_is_added_and_the_reply_says_so(server, policy, caplog):
    with caplog.at_level(logging.WARNING, logger="ravla.serve.server"), PolicyClient(server.url) as c:
        new = c.add_demo(demo(task="close-drawer"))
        again = c.add_demo(demo(task="close-drawer", T=7))
        known = c.add_demo(demo(task="train-task"))
    assert new["segments_added"] == 6 and new["unknown_task"] is True and "close-drawer" in new["note"]
    assert again["unknown_task"] is False and known["unknown_task"] is False  # now it is in the buffer
    logged = [r.getMessage() for r in caplog.records if "new to the buffer" in r.getMessage()]
    assert len(logged) == 1 and "close-drawer" in logged[0]
