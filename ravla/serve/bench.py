"""``ravla bench serve``: what the websocket costs over calling the policy in-process.

Three measurements on one machine, each side in its own fresh process (the server as on a GPU node):
in-process ``policy.infer``; one client's round trip on loopback; ``clients`` concurrent clients'
round trips and the requests per second they get together (the model runs one request at a time,
so that number is the server's capacity, not one client's).

Without a trained store it measures ``SyntheticPolicy``, a numpy stand-in with the UR5e twin's
shapes, and says so in its output: the transport is then nearly all there is to measure.
"""

from __future__ import annotations

import multiprocessing as mp
import os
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


def _serve(target: str | None, method: str | None, threads: int, port: int, conn: Any) -> None:
    from ravla.serve.server import PolicyServer

    policy, _ = load(target, method, threads)
    server = PolicyServer(policy, host="127.0.0.1", port=port).start()
    conn.send(server.port)
    while True:
        time.sleep(3600)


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
    target: str | None, method: str | None, *, requests: int = 200, clients: int = 4, threads: int = 1, port: int = 0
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
        proc, recv = _child(ctx, _serve, target, method, threads, port)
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
    ]
    return {"policy": desc, "rows": rows, "requests": requests, "clients": clients, "threads": threads}
