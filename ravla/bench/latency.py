"""``ravla bench latency``: time of one action chunk vs the number of retrieved segments K (fig. 6).

One chunk = the action head's 4 Euler denoising steps at batch 1 (the part of inference that the
grounding scheme changes; the backbone runs once on the current observation whatever K is, and the
segments' features are cached in the buffer). Measured for K = 1, 2, 4, 8 under ``pairwise`` and
``concat``, all configurations interleaved in random order within every round so that load on the
machine hits them alike; medians with p10 / p90 over ``--runs`` rounds after ``--warmup``.
Cross-attention keys/values are computed once per chunk and reused by the 4 steps; ``--no-cache``
rows recompute them every step, for comparison.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
import typer
from rich.console import Console
from rich.table import Table

from ravla.grounding.concat import ConcatGrounding
from ravla.grounding.pairwise import PairwiseGrounding
from ravla.policy.context import Context
from ravla.policy.head import ActionHead
from ravla.spec import HeadSpec


def _context(k: int, tokens: int, feature_dim: int, state_dim: int, action_dim: int, horizon: int) -> Context:
    g = torch.Generator().manual_seed(k)
    return Context(torch.randn(1, k, tokens, feature_dim, generator=g), torch.randn(1, k, state_dim, generator=g),
                   torch.randn(1, k, horizon, action_dim, generator=g), torch.ones(1, k, horizon, dtype=torch.bool),
                   torch.ones(1, k, dtype=torch.bool), torch.zeros(1))


def measure(ks: list[int], *, runs: int, warmup: int, threads: int, hidden: int, layers: int, heads: int,
            tokens: int, feature_dim: int, state_dim: int, action_dim: int, horizon: int, steps: int,
            no_cache: bool, seed: int = 0) -> dict[str, Any]:
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    spec = HeadSpec(layers=layers, hidden=hidden, heads=heads, horizon=horizon, denoising_steps=steps)
    head = ActionHead(spec, feature_dim=feature_dim, state_dim=state_dim, action_dim=action_dim).eval()
    feats = torch.randn(1, tokens, feature_dim)
    state = torch.randn(1, state_dim)
    configs = []
    for scheme, cls in (("pairwise", PairwiseGrounding), ("concat", ConcatGrounding)):
        for k in ks:
            configs.append({"scheme": scheme, "k": k, "cache": True, "grounding": cls(cls.Options(k=k)),
                            "ctx": _context(k, tokens, feature_dim, state_dim, action_dim, horizon)})
            if no_cache and k in (min(ks), max(ks)):
                configs.append({**configs[-1], "cache": False})

    def one(c: dict[str, Any]) -> None:
        with torch.inference_mode():
            if c["cache"]:
                head.sample(feats, None, state, c["ctx"], c["grounding"], steps=steps)
            else:  # K/V of the memory recomputed at every step
                x = head.initial(1, c["ctx"], c["grounding"], train=False)
                for i in range(steps):
                    x = x + (1 / steps) * head(x, torch.tensor([i / steps]), state, feats, None, c["ctx"], c["grounding"])

    rng = np.random.default_rng(seed)
    times = [[] for _ in configs]
    for r in range(warmup + runs):
        for j in rng.permutation(len(configs)):
            t0 = time.perf_counter()
            one(configs[j])
            dt = time.perf_counter() - t0
            if r >= warmup:
                times[j].append(dt * 1e3)
    seg_len = tokens + 1 + horizon
    rows = []
    for c, t in zip(configs, times):
        mem = tokens + seg_len * (1 if c["scheme"] == "pairwise" else c["k"])
        rows.append({"scheme": c["scheme"], "k": c["k"], "kv_cache": c["cache"], "memory_per_layer": mem,
                     "median_ms": float(np.median(t)), "p10_ms": float(np.percentile(t, 10)),
                     "p90_ms": float(np.percentile(t, 90)), "runs": len(t)})
    for r in rows:
        base = next(b for b in rows if b["scheme"] == r["scheme"] and b["k"] == min(ks) and b["kv_cache"] == r["kv_cache"])
        r["vs_k1"] = r["median_ms"] / base["median_ms"]
    return {"rows": rows, "params": sum(p.numel() for p in head.parameters()),
            "setup": {"threads": threads, "hidden": hidden, "layers": layers, "cross_layers": head.dit.n_cross,
                      "heads": heads, "obs_tokens": tokens, "feature_dim": feature_dim, "horizon": horizon,
                      "denoising_steps": steps, "batch": 1, "runs": runs, "warmup": warmup,
                      "torch": torch.__version__, "machine": platform.processor() or platform.machine()}}


def register(app: typer.Typer) -> None:
    @app.command("latency")
    def bench_latency(
        ks: str = typer.Option("1,2,4,8", help="Numbers of retrieved segments K."),
        runs: int = typer.Option(200, help="Timed rounds (every configuration once per round)."),
        warmup: int = typer.Option(20, help="Untimed rounds first."),
        threads: int = typer.Option(2, help="torch intra-op threads."),
        hidden: int = typer.Option(256, help="Head width (HeadSpec.hidden)."),
        layers: int = typer.Option(16, help="DiT blocks (8 cross-attend)."),
        heads: int = typer.Option(8, help="Attention heads."),
        tokens: int = typer.Option(48, help="Feature tokens per observation/segment (tiny backbone: 2 cameras x 16 + 16 text)."),
        feature_dim: int = typer.Option(128, help="Backbone feature width D."),
        state_dim: int = typer.Option(13, help="State dimension (UR5e: 13)."),
        action_dim: int = typer.Option(7, help="Action dimension (UR5e: 7)."),
        steps: int = typer.Option(4, help="Denoising steps."),
        no_cache: bool = typer.Option(True, "--no-cache/--cache-only", help="Also time K/V recomputed every step."),
        json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the raw results here."),
    ) -> None:
        """Latency of one action chunk for K segments, pairwise vs concat, side by side."""
        k_list = sorted({int(k) for k in ks.split(",") if k.strip()})
        res = measure(k_list, runs=runs, warmup=warmup, threads=threads, hidden=hidden, layers=layers, heads=heads,
                      tokens=tokens, feature_dim=feature_dim, state_dim=state_dim, action_dim=action_dim, horizon=16,
                      steps=steps, no_cache=no_cache)
        console = Console(width=132)
        s = res["setup"]
        table = Table(title=f"one action chunk: {s['denoising_steps']} Euler steps, batch 1, {s['threads']} threads, "
                            f"head {res['params'] / 1e6:.1f} M params ({s['layers']} blocks, {s['cross_layers']} cross), "
                            f"{s['runs']} runs after {s['warmup']} warm-up")
        for col in ("scheme", "K", "K/V cache", "memory/layer", "median ms", "p10 ms", "p90 ms", "x K=min"):
            table.add_column(col, justify="right")
        for r in res["rows"]:
            table.add_row(r["scheme"], str(r["k"]), "yes" if r["kv_cache"] else "no", str(r["memory_per_layer"]),
                          f"{r['median_ms']:.2f}", f"{r['p10_ms']:.2f}", f"{r['p90_ms']:.2f}", f"{r['vs_k1']:.3f}")
        console.print(table)
        pk = {r["k"]: r for r in res["rows"] if r["scheme"] == "pairwise" and r["kv_cache"]}
        ck = {r["k"]: r for r in res["rows"] if r["scheme"] == "concat" and r["kv_cache"]}
        lo, hi = min(k_list), max(k_list)
        ok = pk[hi]["median_ms"] <= 1.10 * pk[lo]["median_ms"]
        console.print(f"pairwise K={hi} / K={lo}: {pk[hi]['vs_k1']:.3f} ({'within' if ok else 'NOT within'} 10%); "
                      f"concat K={hi} / K={lo}: {ck[hi]['vs_k1']:.3f}")
        if json_out:
            json_out.write_text(json.dumps(res, indent=2))
