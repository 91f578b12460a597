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
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import typer
from rich.console import Console
from rich.table import Table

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


def register(app: typer.Typer) -> None:
    @app.command("retrieval")
    def bench_retrieval(
        sizes: str = typer.Option("1e4,1e5,1e6", help="Numbers of keys N, comma-separated."),
        dim: int = typer.Option(512, help="Key dimension (the action-aware retriever's 512)."),
        k: int = typer.Option(8, help="Top-K for recall@K."),
        queries: int = typer.Option(200, help="Timed batch-1 queries per index."),
        warmup: int = typer.Option(10, help="Untimed queries first."),
        threads: int = typer.Option(2, help="torch / faiss threads."),
        index: str = typer.Option("ivf,hnsw", help="faiss index types to compare with exact: ivf, hnsw, flat."),
        hnsw_max: float = typer.Option(1e5, help="Largest N for HNSW (its build is slow: ~6 min at 1e6)."),
        nlist: int = typer.Option(1024, help="IVF lists."),
        nprobe: int = typer.Option(8, help="IVF lists probed per query."),
        bandwidth: bool = typer.Option(True, help="Measure memory bandwidth (numpy copy of 1 GiB)."),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the raw results here."),
    ) -> None:
        """Query latency and recall@K of exact and faiss search vs buffer size N."""
        console = Console(width=132)
        size_list = [int(float(s)) for s in sizes.split(",") if s.strip()]
        kinds = [s.strip() for s in index.split(",") if s.strip()]
        bw = memory_bandwidth() if bandwidth else None
        res = measure(
            size_list,
            dim=dim,
            k=k,
            queries=queries,
            warmup=warmup,
            threads=threads,
            kinds=kinds,
            hnsw_max=int(hnsw_max),
            nlist=nlist,
            nprobe=nprobe,
            log=lambda r: console.log(f"{r['index']} N={r['n']}: {r['median_ms']:.3f} ms"),
        )
        res["memory_bandwidth_gbs"] = bw
        table = Table(
            title=f"top-{k} retrieval, {dim}-d float32 keys, batch-1 queries ({queries} timed), {threads} threads"
        )
        for col in ("index", "N", "build s", "median ms", "p10 ms", "p90 ms", f"recall@{k}", "scan GB/s"):
            table.add_column(col, justify="right")
        for r in res["rows"]:
            table.add_row(
                r["index"],
                f"{r['n']:.0e}",
                f"{r['build_s']:.2f}",
                f"{r['median_ms']:.3f}",
                f"{r['p10_ms']:.3f}",
                f"{r['p90_ms']:.3f}",
                f"{r['recall']:.3f}",
                f"{r['scan_gbs']:.1f}" if r["scan_gbs"] is not None else "",
            )
        console.print(table)
        if bw is not None:
            console.print(f"memory bandwidth (numpy copy of 1 GiB, read + write): {bw:.1f} GB/s")
        if json_out:
            json_out.write_text(json.dumps(res, indent=2))
