"""What decoding a request may cost is bounded before it is built: msgpack's length limits, sized to the
observation spec, refuse a map of millions of keys or an array of millions of nils at its header; frames
are decoded off the event loop, so a crafted 64 MiB frame does not stall the other clients."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from nearest_policy import ACTION_DIM, CAMS, H, NearestPolicy, observation
from websockets.sync.client import connect

from ravla.serve import protocol
from ravla.serve.bench import attack_frames, latency_under_attack
from ravla.serve.client import PolicyClient
from ravla.serve.server import PolicyServer

pytestmark = pytest.mark.timeout(300)
BIG = 64 * 2**20 + 1024  # a server that takes 64 MiB frames (an add_demo policy of a large spec has this limit)


def _int_map(n: int) -> bytes:
    return b"\xdf" + struct.pack(">I", n) + b"".join(b"\xce" + struct.pack(">I", i) + b"\xc0" for i in range(n))


def _nested(depth: int, width: int = 15) -> bytes:
    """fixarrays of ``width`` nested ``depth`` deep: width**depth nils in about as many bytes."""
    out = b"\xc0"
    for _ in range(depth):
        out = bytes([0x90 | width]) + out * width
    return out


def test_the_decode_limits_are_sized_to_the_observation_spec():
    small, wide = NearestPolicy(), NearestPolicy(cameras=tuple(f"cam{i}" for i in range(40)), image_size=(32, 32))
    a, b = PolicyServer(small, port=0).decode_limits, PolicyServer(wide, port=0).decode_limits
    assert a.max_map_len < 100 and a.max_array_len < 100 and a.max_containers < 300
    assert b.max_map_len >= 40 + 4 and b.max_containers > a.max_containers  # one key per camera, and its arrays
    # an add_demo episode of max_demo_steps frames of one camera is the largest binary; without add_demo, a request
    assert a.max_bin_len >= protocol.MAX_DEMO_STEPS * 8 * 8 * 3
    infer_only = NearestPolicy()
    infer_only.add_episode = None
    c = PolicyServer(infer_only, port=0)
    assert c.decode_limits.max_bin_len == c.max_infer_bytes < a.max_bin_len


@pytest.mark.parametrize(
    "frame, says",
    [
        (b"\xdf" + struct.pack(">I", 11_000_000), "declares a map of 11000000 keys"),  # the header is enough
        (b"\xdd" + struct.pack(">I", 67_000_000) + b"\xc0" * 64, "declares a list of 67000000 items"),
        (_nested(6), "more than"),  # 11 M nils in lists of 15: refused once the lists made pass the limit
        (protocol.pack({"type": "infer", "obs": {"instruction": "x" * 100_000}}), "declares a string of 100000"),
    ],
    ids=["map header", "nil array", "nested lists", "long string"],
)
def test_a_frame_declaring_more_than_the_spec_allows_is_refused_before_it_is_built(frame, says):
    with PolicyServer(NearestPolicy(), port=0, max_request_bytes=BIG) as s:
        with pytest.raises(protocol.ProtocolError, match=says):
            protocol.unpack(frame, s.decode_limits)
        with connect(s.url, max_size=None) as ws:
            ws.recv(timeout=5)
            ws.send(frame)
            answer = protocol.unpack(ws.recv(timeout=30))
            assert answer["ok"] is False and says in answer["error"] and "refused before decoding" in answer["error"]
            # the same connection goes on being served
            ws.send(protocol.pack({"type": "infer", "id": 2, "obs": observation()}))
            assert protocol.unpack(ws.recv(timeout=30))["result"]["actions"].shape == (H, ACTION_DIM)


def test_a_complete_map_of_100k_keys_is_refused_by_its_length_not_decoded():
    with PolicyServer(NearestPolicy(), port=0, max_request_bytes=BIG) as s, connect(s.url, max_size=None) as ws:
        ws.recv(timeout=5)
        ws.send(_int_map(100_000))
        answer = protocol.unpack(ws.recv(timeout=30))
    assert "declares a map of 100000 keys" in answer["error"], answer  # before: "observation has no 'images'"


def test_every_valid_request_decodes_within_the_limits():
    """The limits refuse nothing a client sends: an inference, and an add_demo of max_demo_steps steps."""
    policy = NearestPolicy()
    with PolicyServer(policy, port=0, max_demo_steps=300) as s, PolicyClient(s.url) as c:
        assert c.infer(observation())["actions"].shape == (H, ACTION_DIM)
        T, rng = 300, np.random.default_rng(0)
        ep = {
            "data": {
                "action": rng.normal(size=(T, ACTION_DIM)).astype(np.float32),
                "state": rng.normal(size=(T, 13)).astype(np.float32),
                **{f"image.{cam}": np.zeros((T, 8, 8, 3), np.uint8) for cam in CAMS},
            },
            "meta": {"task": "new-task", "instruction": "do the new task", "source": "operator", "success": True},
        }
        assert c.add_demo(ep)["unknown_task"] is True
        raw = protocol.pack({"type": "add_demo", "id": 1, "episode": ep})
        assert protocol.unpack(raw, s.decode_limits)["episode"]["data"]["state"].shape == (T, 13)


@pytest.mark.slow
@pytest.mark.parametrize("n", [1, 4])
@pytest.mark.parametrize("frame", ["map", "nils"])
def test_crafted_64_mib_frames_keep_another_clients_p99_under_half_a_second(frame, n):
    """The issue's attack: 64 MiB frames (a map of 11 M integer keys, an array of 67 M nils) from another
    process, one or four at once; before, each was decoded on the event loop and the other client
    waited 1-10 s (here: the slowest request 2.4-6.2 s)."""
    with PolicyServer(NearestPolicy(), port=0, max_request_bytes=BIG) as s:
        times, answers = latency_under_attack(s.url, [observation()], frame=frame, n=n)
        with PolicyClient(s.url) as c:  # and the server goes on
            assert c.infer(observation())["actions"].shape == (H, ACTION_DIM)
    p99 = float(np.quantile(times, 0.99))
    print(f"{frame} x{n}: {len(times)} requests during it, p99 {p99 * 1e3:.0f} ms, max {max(times) * 1e3:.0f} ms")
    assert p99 < 0.5, (p99, max(times))
    assert max(times) < 2.0, max(times)  # generous (the worst seen here: 0.53 s); 2.4-6.2 s before
    assert len(answers) == n and all("refused before decoding" in a for a in answers), answers


def test_attack_frames_are_what_the_issue_sent():
    frames = attack_frames(2**20)
    assert len(frames["map"]) <= 2**20 and len(frames["nils"]) == 2**20
    assert len(protocol.unpack(frames["map"])) == (2**20 - 5) // 6  # distinct keys
    assert len(protocol.unpack(frames["nils"])) == 2**20 - 5
