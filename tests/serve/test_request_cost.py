"""Bounded request cost: an instruction is capped before anything tokenises it, request sizes are sized
to the observation spec, connections are capped, and a slow request holds others up by at most one
inference."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from nearest_policy import ACTION_DIM, H, NearestPolicy, observation
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from ravla.errors import RavlaError
from ravla.serve import protocol
from ravla.serve.client import PolicyClient
from ravla.serve.server import PolicyServer

pytestmark = pytest.mark.timeout(120)


class NoDemoPolicy(NearestPolicy):
    add_episode = None  # a policy that cannot add demonstrations: requests are inference-sized


def timed_client(url: str, stop: threading.Event, took: list[float]) -> None:
    with PolicyClient(url) as c:
        while not stop.is_set():
            t0 = time.perf_counter()
            c.infer(observation())
            took.append(time.perf_counter() - t0)


def huge_instruction_while_another_client_is_timed(server: PolicyServer) -> tuple[Exception | dict, list[float]]:
    stop, took = threading.Event(), []
    good = threading.Thread(target=timed_client, args=(server.url, stop, took))
    good.start()
    while not took:
        time.sleep(0.01)
    obs = observation()
    obs["instruction"] = "stack the box " * (34 * 2**20 // 14)  # 34 MiB: it took 30-40 s to tokenise
    outcome: Exception | dict
    with connect(server.url, max_size=None, compression=None) as ws:
        ws.recv(timeout=5)
        t0 = time.perf_counter()
        try:
            ws.send(protocol.pack({"type": "infer", "id": 1, "obs": obs}))
            outcome = protocol.unpack(ws.recv(timeout=30))
        except ConnectionClosed as exc:
            outcome = exc
        refused_in = time.perf_counter() - t0
    n_before = len(took)
    time.sleep(0.3)  # the good client goes on being served after it
    stop.set()
    good.join(30)
    assert len(took) > n_before
    assert refused_in < 10, refused_in
    return outcome, took


def test_a_34_mib_instruction_closes_its_connection_and_a_second_client_is_not_held_up(policy):
    with PolicyServer(policy, port=0) as s:  # sized to the spec: an add_demo of 2000 steps, ~1 MB
        assert s.max_request_bytes < 4 * 2**20
        outcome, took = huge_instruction_while_another_client_is_timed(s)
    assert isinstance(outcome, ConnectionClosed) and outcome.rcvd.code == 1009  # message too big
    assert max(took) < 2.0, max(took)  # it waited 26.5 s before


def test_under_the_old_64_mib_limit_the_instruction_is_refused_before_tokenising(policy):
    with PolicyServer(policy, port=0, max_request_bytes=64 * 2**20) as s:
        outcome, took = huge_instruction_while_another_client_is_timed(s)
    assert isinstance(outcome, dict) and outcome["ok"] is False
    # refused at the string's header, before it is even decoded (the decode limits of the observation spec)
    assert "declares a string of" in outcome["error"] and "refused before decoding" in outcome["error"]
    assert max(took) < 2.0, max(took)
    assert policy.calls == len(took)  # the model never saw it


def test_an_instruction_over_1_kib_or_128_words_is_refused(server, policy):
    with PolicyClient(server.url) as c:
        for text, why in (
            ("x" * 1025, "obs.instruction is 1025 bytes; the limit is 1024"),
            ("é" * 600, "is 1200 bytes"),
            ("a " * 200, "has 200 words; the limit is 128"),
        ):
            with pytest.raises(RavlaError, match=why):
                c.infer({**observation(), "instruction": text})
        assert c.infer({**observation(), "instruction": "y" * 1024})["actions"].shape == (H, ACTION_DIM)
    assert policy.calls == 1


def test_request_limits_are_sized_to_the_observation_spec():
    demo_policy, infer_only = NearestPolicy(), NoDemoPolicy()
    with PolicyServer(infer_only, port=0) as s:
        assert s.max_request_bytes == s.max_infer_bytes < 128 * 1024  # two 8x8 cameras and 20 numbers
        with connect(s.url) as ws:
            ws.recv(timeout=5)
            ws.send(b"\0" * (s.max_request_bytes + 1))
            with pytest.raises(ConnectionClosed) as info:
                ws.recv(timeout=5)
        assert info.value.rcvd.code == 1009
        with PolicyClient(s.url) as c:
            assert c.metadata()["server"]["max_request_bytes"] == s.max_request_bytes
            assert c.infer(observation())["actions"].shape == (H, ACTION_DIM)
    with PolicyServer(demo_policy, port=0) as s:
        assert s.max_infer_bytes < s.max_request_bytes < protocol.MAX_REQUEST_BYTES
        with PolicyClient(s.url) as c:
            padded = {**observation(), "padding": np.zeros(s.max_infer_bytes, np.uint8)}
            with pytest.raises(RavlaError, match="'infer' request of .* bytes; the limit"):
                c.infer(padded)


def test_connections_past_the_limit_are_refused_and_the_others_go_on(policy):
    with PolicyServer(policy, port=0, max_connections=2) as s:
        a, b = PolicyClient(s.url), PolicyClient(s.url)
        with pytest.raises(RavlaError, match="HTTP 503"):
            PolicyClient(s.url)
        assert a.infer(observation())["actions"].shape == (H, ACTION_DIM)
        a.close()
        time.sleep(0.2)
        with PolicyClient(s.url) as c:  # a slot is free again
            assert c.infer(observation())["actions"].shape == (H, ACTION_DIM)
        b.close()


def test_a_slow_inference_holds_another_client_up_by_at_most_one_inference():
    delay = 0.4
    slow = NearestPolicy(delay=delay)
    with PolicyServer(slow, port=0) as s:
        stop, took = threading.Event(), []
        busy = threading.Thread(target=timed_client, args=(s.url, stop, took))
        busy.start()
        while not took:
            time.sleep(0.01)
        waits = []
        with PolicyClient(s.url) as c:
            for _ in range(3):
                r = c.infer(observation())
                waits.append(r["server_timing"]["queue_s"])
        stop.set()
        busy.join(10)
    assert max(waits) <= delay * 1.5, waits  # queued behind at most the one inference under way


def test_64_clients_sending_the_largest_requests_leave_a_good_client_served(policy):
    """64 connections at once, each sending requests at the size limit (an add_demo-sized blob of
    junk, then a too-large one): all are answered or closed, the server's memory stays bounded, and a
    63rd-in-line good client is still served in time."""
    import resource

    with PolicyServer(policy, port=0) as s:
        limit = s.max_request_bytes
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        stop, took = threading.Event(), []
        good = threading.Thread(target=timed_client, args=(s.url, stop, took))
        good.start()
        outcomes: list[str] = []

        def attacker(i: int) -> None:
            with connect(s.url, max_size=None, compression=None) as ws:
                ws.recv(timeout=30)
                ws.send(b"\x81" + b"\0" * (limit - 1024))  # msgpack garbage just under the limit
                outcomes.append("answered" if not protocol.unpack(ws.recv(timeout=60))["ok"] else "ok?!")
                try:
                    ws.send(b"\0" * (limit + 1))
                    ws.recv(timeout=60)
                    outcomes.append("not closed?!")
                except ConnectionClosed as exc:
                    outcomes.append("closed" if exc.rcvd is not None and exc.rcvd.code == 1009 else "closed?")

        attackers = [threading.Thread(target=attacker, args=(i,)) for i in range(64)]
        for t in attackers:
            t.start()
        for t in attackers:
            t.join(120)
        stop.set()
        good.join(30)
        grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    assert sorted(set(outcomes)) == ["answered", "closed"] and len(outcomes) == 128, sorted(set(outcomes))
    assert took and max(took) < 5.0, max(took)
    assert grown_mb < 64 * limit * 3 / 2**20 + 200, grown_mb  # a few copies of each request at most
