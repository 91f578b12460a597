"""``ravla bench retrieval``: query latency and recall@K vs exact search, for N keys of dim 512.

For each N (``--sizes``, default 1e4, 1e5, 1e6): unit keys (float32) in clusters of 64 around
random centres (a buffer's segments cluster by task and phase; uniformly random keys have no
meaningful neighbours beyond the first), queries that are perturbed stored keys, batch-1 queries
timed one by one after warm-up. ``exact`` is the torch scan of ``ravla.index.exact``; its effective bandwidth
(N·dim·4 bytes per query / latency) is printed beside this machine's memory bandwidth, measured
as a numpy copy of a 1 GiB array (read + write bytes / time). ``faiss`` IVF-Flat (nlist 1024,
nprobe 8) and HNSW32 report recall@K against the exact result; HNSW's build is slow (≈ 6 min for
10^6 on 2 cores), so it runs only up to ``--hnsw-max`` keys by default.
"""

from __future__ import annotations

import gc
import time
from typing import Any

import numpy as np
import torch

from ravla.index.exact import ExactIndex
from ravla.index.faiss_index import FaissIndex


def memory_bandwidth(gib: float = 1.0, repeats: int = 5) -> float:
    """GB/s of a numpy copy (bytes read + bytes written per second), best of ``repeats``."""
    a = np.ones(int(gib * (1 << 30)) // 4, dtype=np.float32)
    b = np.empty_like(a)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t0)
    return 2 * a.nbytes / best / 1e9


def keys_and_queries(
    n: int, dim: int, n_queries: int, seed: int, per_cluster: int = 64, spread: float = 0.5, noise: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Unit keys (n, dim) around n / ``per_cluster`` random centres — a buffer's segments cluster by
    task and phase — and queries (n_queries, dim): stored keys moved by ``noise`` (ℓ2) and renormalised."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((max(1, n // per_cluster), dim), dtype=np.float32)
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    keys = np.empty((n, dim), dtype=np.float32)
    for s in range(0, n, 1 << 16):  # in blocks: no float64 copy of 2 GB
        m = min(1 << 16, n - s)
        blk = centres[rng.integers(0, len(centres), m)] + (spread / np.sqrt(dim)) * rng.standard_normal(
            (m, dim), dtype=np.float32
        )
        keys[s : s + m] = blk / np.linalg.norm(blk, axis=1, keepdims=True)
    q = keys[rng.choice(n, n_queries, replace=False)] + (noise / np.sqrt(dim)) * rng.standard_normal(
        (n_queries, dim), dtype=np.float32
    )
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return keys, q.astype(np.float32)


def time_queries(index: Any, queries: np.ndarray, k: int, warmup: int) -> tuple[np.ndarray, np.ndarray]:
    for q in queries[:warmup]:
        index.search(q[None], k)
    lat, ids = [], []
    for q in queries:
        t0 = time.perf_counter()
        _, i = index.search(q[None], k)
        lat.append((time.perf_counter() - t0) * 1e3)
        ids.append(i[0])
    return np.asarray(lat), np.stack(ids)


def recall(found: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean([len(set(f) & set(t)) / len(t) for f, t in zip(found, truth, strict=True)]))


def measure(
    sizes: list[int],
    *,
    dim: int,
    k: int,
    queries: int,
    warmup: int,
    threads: int,
    kinds: list[str],
    hnsw_max: int,
    nlist: int,
    nprobe: int,
    seed: int = 0,
    log: Any = None,
) -> dict[str, Any]:
    torch.set_num_threads(threads)
    rows = []
    for n in sizes:
        keys, q = keys_and_queries(n, dim, queries, seed)
        exact = ExactIndex(dim=dim)
        t0 = time.perf_counter()
        exact.add(keys)
        build = time.perf_counter() - t0
        lat, truth = time_queries(exact, q, k, warmup)
        med = float(np.median(lat))
        rows.append(
            {
                "index": "exact",
                "n": n,
                "build_s": build,
                "median_ms": med,
                "p10_ms": float(np.percentile(lat, 10)),
                "p90_ms": float(np.percentile(lat, 90)),
                "recall": 1.0,
                "scan_gbs": n * dim * 4 / (med / 1e3) / 1e9,
            }
        )
        if log:
            log(rows[-1])
        del exact
        gc.collect()
        for kind in kinds:
            if kind == "hnsw" and n > hnsw_max:
                continue
            idx = FaissIndex(FaissIndex.Options(type=kind, nlist=nlist, nprobe=nprobe, threads=threads), dim=dim)
            t0 = time.perf_counter()
            idx.add(keys)
            idx.build()
            build = time.perf_counter() - t0
            lat, found = time_queries(idx, q, k, warmup)
            rows.append(
                {
                    "index": f"faiss-{kind}",
                    "n": n,
                    "build_s": build,
                    "median_ms": float(np.median(lat)),
                    "p10_ms": float(np.percentile(lat, 10)),
                    "p90_ms": float(np.percentile(lat, 90)),
                    "recall": recall(found, truth),
                    "scan_gbs": None,
                }
            )
            if log:
                log(rows[-1])
            del idx
            gc.collect()
        del keys
        gc.collect()
    return {
        "rows": rows,
        "setup": {
            "dim": dim,
            "k": k,
            "queries": queries,
            "warmup": warmup,
            "threads": threads,
            "nlist": nlist,
            "nprobe": nprobe,
            "hnsw_m": 32,
            "torch": torch.__version__,
        },
    }
