"""``ravla bench serve``: what the websocket costs over calling the policy in-process.

Three measurements on one machine, each side in its own fresh process (the server as on a GPU node):
in-process ``policy.infer``; one client's round trip on loopback; ``clients`` concurrent clients'
round trips and the requests per second they get together (the model runs one request at a time,
so that number is the server's capacity, not one client's).

With ``attacks``, also one client's round trips while one and then four other connections each
send a crafted 64 MiB msgpack frame (``attack_frames``: a map of 11 M integer keys, an array of 67 M
nils), sent from a process of their own, to a server that takes frames of that size (as one of an
add_demo policy with a large spec does): what a hostile client costs the others.

Without a trained store it measures ``SyntheticPolicy``, a numpy stand-in with the UR5e twin's
shapes, and says so in its output: the transport is then nearly all there is to measure.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import struct
import threading
import time
from typing import Any

import numpy as np

from ravla.errors import RavlaError

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
SYNTHETIC = (
    "synthetic stand-in (numpy: mean-pooled image features, cosine top-1 over 1024 keys of 512-d; "
    "not a trained ravla policy)"
)


class SyntheticPolicy:
    """infer/reset/metadata with the UR5e twin's shapes: 2 cameras 96x96, state 13, action 7, horizon 16."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.proj = rng.normal(size=(3 * 2 + 13, 512)).astype(np.float32)
        keys = rng.normal(size=(1024, 512)).astype(np.float32)
        self.keys = keys / np.linalg.norm(keys, axis=1, keepdims=True)
        self.chunks = rng.normal(size=(1024, 16, 7)).astype(np.float32)

    def metadata(self) -> dict[str, Any]:
        return {
            "method": "synthetic",
            "horizon": 16,
            "action_dim": 7,
            "state_dim": 13,
            "cameras": ["agentview", "wrist"],
            "image_size": [96, 96],
            "control_hz": 10.0,
            "spec_hash": None,
        }

    def reset(self) -> None:
        pass

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        feats = [obs["images"][c].reshape(-1, 3).mean(0) / 255.0 for c in ("agentview", "wrist")]
        z = np.concatenate([*feats, obs["state"]]).astype(np.float32) @ self.proj
        s = self.keys @ (z / (np.linalg.norm(z) + 1e-8))
        i = int(np.argmax(s))
        return {"actions": self.chunks[i], "segment_ids": np.array([i]), "scores": s[i : i + 1]}


def load(target: str | None, method: str | None, threads: int) -> tuple[Any, str]:
    if target is None:
        return SyntheticPolicy(), SYNTHETIC
    import torch

    from ravla.policy.load import load_policy
    from ravla.serve.cli import _store_of

    torch.set_num_threads(threads)
    _, store = _store_of(target)
    return load_policy(store, method, threads=threads), f"{method} from {target} (ravla.load_policy)"


def observation(meta: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    size = meta.get("image_size") or [96, 96]
    hw = (size, size) if isinstance(size, int) else tuple(size)
    return {
        "images": {c: rng.integers(0, 255, (*hw, 3), dtype=np.uint8) for c in meta.get("cameras") or []},
        "state": rng.normal(size=int(meta["state_dim"])).astype(np.float32),
        "instruction": "stack the box",
    }


def _serve(
    target: str | None, method: str | None, threads: int, port: int, max_request_bytes: int | None, conn: Any
) -> None:
    from ravla.serve.server import PolicyServer

    policy, _ = load(target, method, threads)
    server = PolicyServer(policy, host="127.0.0.1", port=port, max_request_bytes=max_request_bytes).start()
    conn.send(server.port)
    while True:
        time.sleep(3600)


ATTACK_BYTES = 64 * 2**20  # the most any ravla server takes in one frame (MAX_REQUEST_BYTES)


def attack_frames(size: int = ATTACK_BYTES) -> dict[str, bytes]:
    """Two msgpack frames of ``size`` bytes that cost seconds to decode without limits: a map of
    ``size / 6`` distinct integer keys (11 M at 64 MiB) to nil, and an array of ``size - 5`` nils (67 M)."""
    n = (size - 5) // 6
    rows = np.empty((n, 6), np.uint8)
    rows[:, 0], rows[:, 5] = 0xCE, 0xC0  # uint32 key, nil value
    rows[:, 1:5] = np.arange(n, dtype=">u4").view(np.uint8).reshape(n, 4)
    return {
        "map": b"\xdf" + struct.pack(">I", n) + rows.tobytes(),
        "nils": b"\xdd" + struct.pack(">I", size - 5) + b"\xc0" * (size - 5),
    }


def _attacker(url: str, frame: str, n: int, size: int, conn: Any) -> None:
    """n connections, each sending one crafted frame at the same moment; (start, end, answers) back."""
    from websockets.sync.client import connect

    data = attack_frames(size)[frame]
    sockets = [connect(url, max_size=None, compression=None, open_timeout=30) for _ in range(n)]
    for ws in sockets:
        ws.recv(timeout=30)  # the metadata frame
    conn.send("ready")
    conn.recv()
    answers: list[str] = [""] * n

    def one(i: int) -> None:
        try:
            sockets[i].send(data)
            got = sockets[i].recv(timeout=300)
            answers[i] = got if isinstance(got, str) else str(_error_of(got))
        except Exception as exc:  # a close is an answer too
            answers[i] = f"{type(exc).__name__}: {exc}"

    ts = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    t0 = time.perf_counter()
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    conn.send((t0, time.perf_counter(), answers))
    for ws in sockets:
        ws.close()


def _error_of(frame: bytes) -> Any:
    from ravla.serve import protocol

    answer = protocol.unpack(frame)
    return answer.get("error") if isinstance(answer, dict) else answer


def latency_under_attack(
    url: str, obs: list[dict[str, Any]], *, frame: str, n: int, size: int = ATTACK_BYTES, timeout: float = 300.0
) -> tuple[list[float], list[str]]:
    """One client's round-trip times (s) of the requests under way while ``n`` other connections, from
    a process of their own, each send the crafted ``frame`` (``attack_frames``); and their answers."""
    from ravla.serve.client import PolicyClient

    recv, send = mp.get_context("spawn").Pipe()
    proc = mp.get_context("spawn").Process(target=_attacker, args=(url, frame, n, size, send), daemon=True)
    proc.start()
    stop, took = threading.Event(), []

    def client() -> None:
        with PolicyClient(url) as c:
            i = 0
            while not stop.is_set():
                t0 = time.perf_counter()
                c.infer(obs[i % len(obs)])
                took.append((t0, time.perf_counter()))
                i += 1

    worker = threading.Thread(target=client, daemon=True)
    try:
        if not recv.poll(timeout) or recv.recv() != "ready":
            raise RavlaError(f"the attacking process did not connect to {url} within {timeout:.0f} s")
        worker.start()
        time.sleep(0.5)  # the client is in its stride before the frames go
        recv.send("go")
        if not recv.poll(timeout):
            raise RavlaError(f"the crafted frames were not answered within {timeout:.0f} s")
        a0, a1, answers = recv.recv()
        time.sleep(0.2)
    finally:
        stop.set()
        worker.join(30)
        proc.join(30)
        if proc.is_alive():
            proc.kill()
    # perf_counter is system-wide on Linux (CLOCK_MONOTONIC): the two processes' times compare
    during = [b - a for a, b in took if b >= a0 and a <= a1]
    return during, answers


def _row(name: str, times: list[float], rps: float | None = None) -> dict[str, Any]:
    t = np.array(times) * 1e3
    return {
        "name": name,
        "median_ms": float(np.median(t)),
        "p99_ms": float(np.quantile(t, 0.99)),
        "n": len(t),
        "rps": rps,
    }


def _inprocess(target: str | None, method: str | None, threads: int, requests: int, conn: Any) -> None:
    policy, desc = load(target, method, threads)
    meta = policy.metadata()
    rng = np.random.default_rng(0)
    obs = [observation(meta, rng) for _ in range(8)]
    for o in obs[:3]:
        policy.infer(o)  # warm-up (first calls allocate)
    times = []
    for i in range(requests):
        t0 = time.perf_counter()
        policy.infer(obs[i % len(obs)])
        times.append(time.perf_counter() - t0)
    conn.send((desc, meta, times))


def _child(ctx: Any, target: Any, *args: Any) -> tuple[Any, Any]:
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=target, args=(*args, send), daemon=True)
    proc.start()
    return proc, recv


def bench(
    target: str | None,
    method: str | None,
    *,
    requests: int = 200,
    clients: int = 4,
    threads: int = 1,
    port: int = 0,
    attacks: bool = False,
) -> dict[str, Any]:
    """Both sides run in fresh processes with the same thread settings (``threads`` for torch and
    the BLAS libraries: a multithreaded BLAS on a busy CPU costs a worker thread tens of ms)."""
    from ravla.serve.client import PolicyClient

    ctx = mp.get_context("spawn")
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: str(threads) for k in _THREAD_VARS})
    try:
        proc, recv = _child(ctx, _inprocess, target, method, threads, requests)
        if not recv.poll(600):
            raise RavlaError("the in-process measurement did not finish within 600 s")
        desc, meta, inproc = recv.recv()
        proc.join(10)
        proc, recv = _child(ctx, _serve, target, method, threads, port, ATTACK_BYTES + 1024 if attacks else None)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    rng = np.random.default_rng(0)
    obs = [observation(meta, rng) for _ in range(8)]
    try:
        if not recv.poll(300):
            raise RavlaError("the benchmark's policy server did not start within 300 s")
        url = f"ws://127.0.0.1:{recv.recv()}"
        with PolicyClient(url) as c:
            for o in obs[:3]:
                c.infer(o)
            one, server_side, model = [], [], []
            for i in range(requests):
                r = c.infer(obs[i % len(obs)])
                one.append(r["roundtrip_s"])
                server_side.append(r["server_timing"]["server_s"])
                model.append(r["server_timing"]["model_s"])
        lat: list[list[float]] = [[] for _ in range(clients)]
        per = max(1, requests // clients)
        conns = [PolicyClient(url) for _ in range(clients)]
        barrier = threading.Barrier(clients + 1)

        def work(k: int) -> None:
            barrier.wait()
            for i in range(per):
                lat[k].append(conns[k].infer(obs[(i + k) % len(obs)])["roundtrip_s"])

        ts = [threading.Thread(target=work, args=(k,)) for k in range(clients)]
        for t in ts:
            t.start()
        barrier.wait()
        t0 = time.perf_counter()
        for t in ts:
            t.join()
        wall = time.perf_counter() - t0
        for c2 in conns:
            c2.close()
        attacked = []
        for frame, what in (("map", "a map of 11 M keys"), ("nils", "an array of 67 M nils")) if attacks else ():
            for n in (1, 4):
                times, answers = latency_under_attack(url, obs, frame=frame, n=n)
                name = f"1 client, during {n} crafted 64 MiB frame{'s' if n > 1 else ''} ({what})"
                attacked.append((name, times, answers))
    finally:
        proc.terminate()
        proc.join(5)
        recv.close()
    flat = [x for xs in lat for x in xs]
    rows = [
        _row("in-process infer", inproc, 1.0 / float(np.mean(inproc))),
        _row("loopback round trip, 1 client", one, 1.0 / float(np.mean(one))),
        _row("  of which server-side", server_side),
        _row("  of which the model", model),
        _row(f"loopback round trip, {clients} clients", flat, len(flat) / wall),
        *(_row(name, times) for name, times, _ in attacked),
    ]
    return {
        "policy": desc,
        "rows": rows,
        "requests": requests,
        "clients": clients,
        "threads": threads,
        "attack_answers": {name: sorted(set(answers)) for name, _, answers in attacked},
    }
