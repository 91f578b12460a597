"""The attacks of issue 18 against the real (small) trained policy, over the wire: finite garbage that
gave all-NaN chunks with ``ok: true``, and a 34 MiB instruction that held a second client up."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import ur5e_demos

from ravla.embodiment import SEED_BASE
from ravla.errors import RavlaError
from ravla.policy.load import load_policy


def first_obs(ep):
    return {
        "images": {c: ep.image(c)[0] for c in ep.cameras},
        "state": ep.data["state"][0].copy(),
        "instruction": ep.meta.instruction,
    }


@pytest.mark.slow
def test_finite_garbage_never_gives_an_ok_answer_from_the_real_policy(ur5e_run):
    from ravla.serve.client import PolicyClient
    from ravla.serve.server import PolicyServer

    store, emb = ur5e_run["store"], ur5e_run["emb"]
    demo = ur5e_demos.demo(emb, "stack-box", SEED_BASE["context"] + 81, "context")
    huge = first_obs(demo)
    huge["state"][0] = 3e38
    bad_demo = ur5e_demos.demo(emb, "stack-box", SEED_BASE["context"] + 82, "context")
    bad_demo.data["action"] = (bad_demo.data["action"] * 0 + 1e30).astype(np.float32)
    for max_sigma in (1e3, None):  # the screen on, and off: then the chunk check must still catch it
        policy = load_policy(store, "ra-vla", tasks=["close-drawer"])
        with PolicyServer(policy, port=0, max_sigma=max_sigma) as s, PolicyClient(s.url) as c:
            with pytest.raises(RavlaError, match="standard deviations" if max_sigma else "non-finite action chunk"):
                c.infer(huge)
            if max_sigma:
                with pytest.raises(RavlaError, match="episode.data.action.* standard deviations"):
                    c.add_demo(bad_demo)
                ok = c.infer(first_obs(demo))
                assert np.isfinite(ok["actions"]).all() and ok["actions"].shape == (16, 7)
            else:
                c.add_demo(bad_demo)  # unscreened: the buffer now holds chunks of 1e30
                refused = 0
                for o in (first_obs(bad_demo), first_obs(demo)):
                    try:
                        out = c.infer(o)
                    except RavlaError as exc:  # retrieving it gives NaN: an error, never ok
                        assert "non-finite action chunk" in str(exc)
                        refused += 1
                    else:
                        assert np.isfinite(out["actions"]).all()
                assert refused >= 1  # the attack did reach the model, and was caught at the chunk


@pytest.mark.slow
def test_a_34_mib_instruction_does_not_hold_up_a_second_client_of_the_real_policy(ur5e_run):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from ravla.serve import protocol
    from ravla.serve.client import PolicyClient
    from ravla.serve.server import PolicyServer

    store, emb = ur5e_run["store"], ur5e_run["emb"]
    demo = ur5e_demos.demo(emb, "stack-box", SEED_BASE["context"] + 83, "context")
    obs = first_obs(demo)
    policy = load_policy(store, "ra-vla")
    with PolicyServer(policy, port=0, max_request_bytes=64 * 2**20) as s:  # the old limit: the cap must hold alone
        stop, took = threading.Event(), []

        def good() -> None:
            with PolicyClient(s.url) as c:
                while not stop.is_set():
                    t0 = time.perf_counter()
                    c.infer(obs)
                    took.append(time.perf_counter() - t0)

        t = threading.Thread(target=good)
        t.start()
        while not took:
            time.sleep(0.01)
        one = float(np.median(took)) if len(took) > 1 else took[0]
        big = {**obs, "instruction": "close the drawer " * (34 * 2**20 // 17)}
        with connect(s.url, max_size=None, compression=None) as ws:
            ws.recv(timeout=10)
            ws.send(protocol.pack({"type": "infer", "id": 1, "obs": big}))
            try:
                answer = protocol.unpack(ws.recv(timeout=60))
            except ConnectionClosed:
                answer = {"ok": False, "error": "closed"}
        n = len(took)
        time.sleep(1.0)
        stop.set()
        t.join(60)
    assert answer["ok"] is False
    assert len(took) > n and max(took) < 2.0 + 3 * one, (max(took), one)  # was 26.5 s
