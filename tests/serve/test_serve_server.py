"""The policy server and its client, over real websockets on loopback."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
from nearest_policy import ACTION_DIM, CAMS, STATE_DIM, H, NearestPolicy, observation
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from ravla.data.episode import Episode, EpisodeMeta
from ravla.errors import RavlaError
from ravla.serve import protocol
from ravla.serve.client import PolicyClient
from ravla.serve.server import PolicyServer

pytestmark = pytest.mark.timeout(60)


def test_metadata_arrives_on_connect(server, policy):
    with PolicyClient(server.url) as c:
        meta = c.metadata()
    assert meta["method"] == "nearest" and meta["horizon"] == H
    assert meta["action_dim"] == ACTION_DIM and meta["state_dim"] == STATE_DIM and meta["cameras"] == list(CAMS)
    assert meta["normalization"] == policy.metadata()["normalization"]
    assert meta["metadata_hash"] == protocol.metadata_hash(policy.metadata())
    assert meta["server"]["add_demo"] is True


def test_infer_round_trip_equals_in_process_inference(server, policy):
    obs = observation()
    want = policy.infer(obs)
    with PolicyClient(server.url) as c:
        got = c.infer(obs)
        c.reset()
    np.testing.assert_array_equal(got["actions"], want["actions"])
    assert got["actions"].dtype == np.float32 and got["actions"].shape == (H, ACTION_DIM)
    np.testing.assert_array_equal(got["segment_ids"], want["segment_ids"])
    t = got["server_timing"]
    assert 0 <= t["model_s"] <= t["server_s"] <= got["roundtrip_s"]
    assert policy.resets == 1


def test_non_loopback_bind_needs_a_token(policy):
    with pytest.raises(RavlaError, match="needs a token"):
        PolicyServer(policy, host="0.0.0.0", port=0)


def test_requests_without_the_token_are_refused(policy):
    token = "s3cret-token-123"
    with PolicyServer(policy, host="127.0.0.1", port=0, token=token) as s:
        with pytest.raises(RavlaError, match="missing or wrong token"):
            PolicyClient(s.url)
        with pytest.raises(RavlaError, match="missing or wrong token"):
            PolicyClient(s.url, token="wrong-token-456")
        with PolicyClient(s.url, token=token) as c:
            assert c.infer(observation())["actions"].shape == (H, ACTION_DIM)
            assert c.health()["method"] == "nearest"
        with connect(s.url + f"/?token={token}") as ws:  # the query form works too
            assert protocol.unpack(ws.recv(timeout=5))["method"] == "nearest"  # the metadata frame
        # the health check answers without the token, and says nothing about the policy then
        with urllib.request.urlopen(f"http://127.0.0.1:{s.port}/healthz", timeout=5) as r:
            body = json.loads(r.read())
        assert body["status"] == "ok" and "method" not in body
    assert policy.calls == 1


def _ask(ws, message) -> dict:
    ws.send(message)
    return protocol.unpack(ws.recv(timeout=5))


def test_malformed_requests_are_answered_while_another_client_is_served(server, policy):
    served, stop = [], threading.Event()

    def other_client():
        with PolicyClient(server.url) as c:
            while not stop.is_set():
                served.append(c.infer(observation())["actions"].shape)

    t = threading.Thread(target=other_client)
    t.start()
    try:
        bad_state = observation()
        bad_state["state"] = np.zeros(5, np.float32)
        bad_image = observation()
        bad_image["images"]["front"] = np.zeros((8, 8, 3), np.float32)
        missing_cam = observation()
        del missing_cam["images"]["wrist"]
        cases = [
            (b"\xc1\xc1 not msgpack", "not a msgpack message"),
            ("a text frame", "binary msgpack"),
            (protocol.pack([1, 2, 3]), "a request is a map"),
            (protocol.pack({"type": "explode", "id": 1}), "unknown request type"),
            (protocol.pack({"type": "infer", "id": 2, "obs": bad_state}), r"shape \(5,\).*\(13,\)"),
            (protocol.pack({"type": "infer", "id": 3, "obs": bad_image}), "must be uint8"),
            (protocol.pack({"type": "infer", "id": 4, "obs": missing_cam}), "cameras"),
            (protocol.pack({"type": "infer", "id": 5, "obs": {"state": 1}}), "no 'images'"),
            (protocol.pack({"type": "add_demo", "id": 6, "episode": {"data": {}, "meta": {}}}), "meta.task"),
            (
                protocol.pack(
                    {
                        "type": "infer",
                        "id": 7,
                        "obs": {
                            **observation(),
                            "state": {"__ndarray__": True, "data": b"\0" * 3, "dtype": "<f4", "shape": [13]},
                        },
                    }
                ),
                "has 3 bytes",
            ),
        ]
        with connect(server.url) as ws:
            assert protocol.unpack(ws.recv(timeout=5))["method"] == "nearest"  # the metadata frame
            for message, why in cases:
                answer = _ask(ws, message)
                assert answer["ok"] is False, message
                assert re.search(why, answer["error"]), (why, answer["error"])
            good = _ask(ws, protocol.pack({"type": "infer", "id": 9, "obs": observation()}))
            assert good["ok"] and good["id"] == 9  # the same connection goes on
        deadline = time.monotonic() + 10  # on a loaded machine the other client may only now be connected
        while not served and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        stop.set()
        t.join(10)
    assert len(served) > 0 and all(s == (H, ACTION_DIM) for s in served)


def test_an_oversized_request_closes_only_its_connection(policy):
    with PolicyServer(policy, port=0, max_request_bytes=64 * 1024) as s, PolicyClient(s.url) as other:
        with connect(s.url) as ws:
            ws.recv(timeout=5)
            ws.send(b"\0" * (100 * 1024))
            with pytest.raises(ConnectionClosed) as info:
                ws.recv(timeout=5)
        assert info.value.rcvd.code == 1009  # message too big
        assert other.infer(observation())["actions"].shape == (H, ACTION_DIM)


def test_add_demo_changes_the_next_retrieval_without_a_restart(server, policy):
    rng = np.random.default_rng(7)
    T = 6
    demo_state = (rng.normal(size=(T, STATE_DIM)) * 0.1 + 5.0).astype(np.float32)  # far from every stored key
    demo_action = rng.normal(size=(T, ACTION_DIM)).astype(np.float32)
    episode = Episode(
        {"action": demo_action, "state": demo_state, **{f"image.{c}": np.zeros((T, 8, 8, 3), np.uint8) for c in CAMS}},
        EpisodeMeta(task="close-drawer", instruction="close the drawer", source="teleop", split="context"),
    )
    obs = observation(state=demo_state[2] + 0.01)
    with PolicyClient(server.url) as c:
        before = c.infer(obs)
        assert before["segment_tasks"] == ["train-task"]
        n0 = c.metadata()["buffer_segments"]
        added = c.add_demo(episode)
        after = c.infer(obs)
        assert added["segments_added"] == T and c.metadata()["buffer_segments"] == n0 + T
    assert after["segment_tasks"] == ["close-drawer"]
    assert int(after["segment_ids"][0]) == added["rows"][2]
    np.testing.assert_array_equal(after["actions"][:H], demo_action[2 : 2 + H])
    # a new client sees the grown buffer in its metadata
    with PolicyClient(server.url) as c2:
        assert c2.metadata()["buffer_segments"] == n0 + T


def test_the_event_loop_answers_while_the_model_runs():
    slow = NearestPolicy(delay=0.8)
    with PolicyServer(slow, port=0) as s, PolicyClient(s.url) as c:
        t = threading.Thread(target=c.infer, args=(observation(),))
        t.start()
        time.sleep(0.1)  # the model is now busy
        t0 = time.perf_counter()
        health = PolicyClient(s.url)  # a handshake and its metadata
        health.health()
        bad = health.request  # a malformed request is refused right away, without the model
        with pytest.raises(RavlaError, match="unknown request type"):
            bad("nope")
        took = time.perf_counter() - t0
        health.close()
        t.join(5)
    assert took < 0.4, took


def test_client_imports_without_torch():
    code = (
        "import sys; import ravla.serve.client, ravla.serve.protocol; "
        "bad = [m for m in ('torch', 'transformers', 'zarr') if m in sys.modules]; "
        "assert not bad, bad; print('ok')"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_a_lost_server_is_a_clear_error_for_the_client(policy):
    s = PolicyServer(policy, port=0).start()
    c = PolicyClient(s.url, timeout=5)
    s.stop()
    with pytest.raises(RavlaError, match="connection closed"):
        c.infer(observation())


def test_warmup_runs_one_inference_before_listening(policy):
    with PolicyServer(policy, port=0, warmup=True) as s:
        assert policy.calls == 1 and policy.resets == 1
        with PolicyClient(s.url) as c:
            c.infer(observation())
    assert policy.calls == 2
