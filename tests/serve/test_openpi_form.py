"""openpi's form on the default server, over real websockets: the metadata frame on connect, a bare
observation in, the result map out, errors as text frames, ``Api-Key`` as the token; ravla's
envelope on the same connection. (The real openpi-client is in test_openpi_client.py.)"""

from __future__ import annotations

import numpy as np
import pytest
from nearest_policy import ACTION_DIM, H, observation
from websockets.sync.client import connect

from ravla.errors import RavlaError
from ravla.serve import protocol
from ravla.serve.client import PolicyClient
from ravla.serve.server import PolicyServer

pytestmark = pytest.mark.timeout(60)
TOKEN = "s3cret-token-123"


def test_a_bare_observation_is_answered_with_the_result_map(server, policy):
    obs = observation()
    want = policy.infer(obs)["actions"]
    with connect(server.url) as ws:
        meta = protocol.unpack(ws.recv(timeout=5))
        assert meta["method"] == "nearest" and meta["action_dim"] == ACTION_DIM and meta["server"]["openpi"] is True
        answers = []
        for _ in range(2):
            ws.send(protocol.pack(obs))
            answers.append(protocol.unpack(ws.recv(timeout=5)))
    first, second = answers
    assert "ok" not in first and "id" not in first  # not the envelope
    np.testing.assert_array_equal(first["actions"], want)
    assert first["actions"].shape == (H, ACTION_DIM) and first["actions"].dtype == np.float32
    assert first["segment_tasks"] == ["train-task"]  # the policy's other outputs travel too
    t = first["server_timing"]
    assert 0 <= t["infer_ms"] <= t["server_ms"] and "prev_total_ms" not in t
    assert second["server_timing"]["prev_total_ms"] >= t["server_ms"]  # openpi's: the previous cycle


def test_openpi_prompt_is_the_instruction(server):
    obs = observation()
    obs["prompt"] = obs.pop("instruction")
    with connect(server.url) as ws:
        ws.recv(timeout=5)
        ws.send(protocol.pack(obs))
        assert protocol.unpack(ws.recv(timeout=5))["actions"].shape == (H, ACTION_DIM)
        ws.send(protocol.pack({**obs, "prompt": "x" * 1025}))  # and screened as the instruction is
        assert "1025 bytes" in ws.recv(timeout=5)


def test_a_bad_bare_observation_gets_a_text_frame_and_the_connection_goes_on(server, policy):
    assert server.max_infer_bytes < server.max_request_bytes  # so the padded one below is refused, not closed
    bad_state = {**observation(), "state": np.zeros(5, np.float32)}
    far = {**observation(), "state": np.full(13, 3e38, np.float32)}
    with connect(server.url) as ws:
        ws.recv(timeout=5)
        for obs, why in (
            (bad_state, "obs.state has shape (5,), the policy expects (13,)"),
            ({"image": 1}, "observation has no 'images'"),
            (far, "standard deviations from the store's mean"),
            ({**observation(), "pad": b"\0" * server.max_infer_bytes}, "the limit for the policy's observation spec"),
        ):
            ws.send(protocol.pack(obs))
            answer = ws.recv(timeout=5)
            assert isinstance(answer, str) and why in answer, answer
            assert "\n" not in answer  # one line, no traceback
        ws.send(protocol.pack(observation()))
        assert protocol.unpack(ws.recv(timeout=5))["actions"].shape == (H, ACTION_DIM)
        # an envelope on the same connection is answered as an envelope
        ws.send(protocol.pack({"type": "reset", "id": 7}))
        answer = protocol.unpack(ws.recv(timeout=5))
        assert answer["ok"] is True and answer["id"] == 7
    assert policy.calls == 1 and policy.resets == 1  # the bad ones never reached the model


def test_api_key_is_accepted_as_the_token(policy):
    with PolicyServer(policy, port=0, token=TOKEN) as s:
        with connect(s.url, additional_headers={"Authorization": f"Api-Key {TOKEN}"}) as ws:
            assert protocol.unpack(ws.recv(timeout=5))["method"] == "nearest"
            ws.send(protocol.pack(observation()))
            assert protocol.unpack(ws.recv(timeout=5))["actions"].shape == (H, ACTION_DIM)
        for header in (f"Api-Key {TOKEN[:-1]}", f"Api-Key  {TOKEN}", f"Token {TOKEN}", TOKEN):
            with pytest.raises(Exception, match="401"):
                with connect(s.url, additional_headers={"Authorization": header}):
                    pass


def test_the_ravla_client_refuses_a_server_whose_first_frame_is_not_ravla_metadata(policy):
    import asyncio
    import threading

    from websockets.asyncio.server import serve

    async def openpi_like(ws):  # openpi's server sends a bare metadata map, with no 'server' entry
        await ws.send(protocol.pack({"action_dim": 7}))
        await ws.wait_closed()

    ready, stop, port = threading.Event(), threading.Event(), []

    async def main():
        async with serve(openpi_like, "127.0.0.1", 0) as srv:
            port.append(srv.sockets[0].getsockname()[1])
            ready.set()
            while not stop.is_set():
                await asyncio.sleep(0.02)

    t = threading.Thread(target=lambda: asyncio.run(main()))
    t.start()
    try:
        ready.wait(5)
        with pytest.raises(RavlaError, match="not a ravla policy server"):
            PolicyClient(f"ws://127.0.0.1:{port[0]}")
    finally:
        stop.set()
        t.join(5)
