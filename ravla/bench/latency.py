"""``ravla bench latency``: time of one whole action chunk vs the number of retrieved segments K (fig. 6).

One chunk = what the policy does per call once its context is chosen: the backbone on the current
observation (its input tokens, then its fusion — over the query alone, or, for the schemes that
prompt it with the retrieved segments, over the query and the K segments), then the action head's
4 Euler denoising steps at batch 1, then RICL's blend. Retrieval itself (one key, one top-K) is
left out: the context is given, as in the evaluation's latency-vs-K curve. Timed for ``none`` (no
K), ``pairwise`` (RA-VLA), ``concat`` (RAEA) and ``ricl`` at K = 1, 2, 4, 8, all configurations
interleaved in random order within every round so that load on the machine hits them alike;
medians with p10 / p90 over ``--runs`` rounds after ``--warmup``. The backbone is ``--backbone``
with its default options: ``tiny`` (random weights: timing does not depend on them) or a frozen one
such as ``efficientnet-lite0``; the head the default ``HeadSpec``.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import typer
from rich.console import Console
from rich.table import Table

from ravla.grounding.concat import ConcatGrounding
from ravla.grounding.none import NoGrounding
from ravla.grounding.pairwise import PairwiseGrounding
from ravla.grounding.ricl import RiclGrounding
from ravla.policy.context import Context
from ravla.policy.head import DiTHead
from ravla.policy.prompt import PromptEncoder, conditioned_features
from ravla.registry import registry
from ravla.spec import HeadSpec

CAMERAS = ("front", "wrist")
INSTRUCTION = "close the drawer"
SCHEMES = {"pairwise": PairwiseGrounding, "concat": ConcatGrounding, "ricl": RiclGrounding}
FLAT = 0.10  # pairwise is "flat in K" when its largest K's median is within ±10 % of its smallest K's


def within(ratio: float, tolerance: float = FLAT) -> bool:
    """``ratio`` within ± ``tolerance`` of 1, both ways: a chunk 30 % faster at K = 8 is no flatter
    than one 30 % slower (either says the measurement, not the scheme, moved)."""
    return abs(ratio - 1.0) <= tolerance + 1e-12  # 1.1 is within 10 %, its float error aside


def _context(
    k: int, n_tok: int, token_dim: int, feature_dim: int, state_dim: int, action_dim: int, horizon: int
) -> Context:
    """K random segments with features H' (1, K, n_tok, D) and input tokens (1, K, n_tok, E)."""
    g = torch.Generator().manual_seed(k)
    return Context(
        torch.randn(1, k, n_tok, feature_dim, generator=g),
        torch.randn(1, k, state_dim, generator=g),
        torch.randn(1, k, horizon, action_dim, generator=g),
        torch.ones(1, k, horizon, dtype=torch.bool),
        torch.ones(1, k, dtype=torch.bool),
        torch.rand(1, generator=g),
        torch.randn(1, k, n_tok, token_dim, generator=g),
        torch.ones(1, k, n_tok, dtype=torch.bool),
    )


def measure(
    ks: list[int],
    *,
    runs: int,
    warmup: int,
    threads: int,
    hidden: int,
    layers: int,
    heads: int,
    image_size: int,
    state_dim: int,
    action_dim: int,
    horizon: int,
    steps: int,
    seed: int = 0,
    backbone_kind: str = "tiny",
) -> dict[str, Any]:
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    reg = registry()
    backbone = reg.build(
        "backbones",
        reg.options("backbones", {"kind": backbone_kind}, where="--backbone"),
        cameras=list(CAMERAS),
        image_size=(image_size, image_size),
    ).eval()
    backbone.prepare()
    spec = HeadSpec(layers=layers, hidden=hidden, heads=heads, horizon=horizon, denoising_steps=steps)
    head = DiTHead(spec, feature_dim=backbone.feature_dim, state_dim=state_dim, action_dim=action_dim).eval()
    prompt = PromptEncoder(backbone.token_dim, state_dim, action_dim, horizon).eval()
    rng = np.random.default_rng(seed)
    images = {
        c: torch.from_numpy(rng.integers(0, 255, (1, image_size, image_size, 3), dtype=np.uint8)) for c in CAMERAS
    }
    state = torch.randn(1, state_dim)
    n_tok = backbone.n_tokens
    configs = [{"scheme": "none", "k": 0, "grounding": NoGrounding(), "ctx": None}]
    for scheme, cls in SCHEMES.items():
        for k in ks:
            ctx = _context(k, n_tok, backbone.token_dim, backbone.feature_dim, state_dim, action_dim, horizon)
            configs.append({"scheme": scheme, "k": k, "grounding": cls(cls.Options(k=k)), "ctx": ctx})

    def one(c: dict[str, Any]) -> int:
        """One chunk; returns the length of H_t the head cross-attends to."""
        with torch.inference_mode():
            g = c["grounding"]
            tok = backbone.tokens(images, [INSTRUCTION])
            h, m = conditioned_features(backbone, prompt if g.conditions_backbone else None, tok, c["ctx"])
            head.sample(h, m, state, c["ctx"], g, steps=steps)
            return int(h.shape[1])

    lengths = [one(c) for c in configs]
    times: list[list[float]] = [[] for _ in configs]
    for r in range(warmup + runs):
        for j in rng.permutation(len(configs)):
            t0 = time.perf_counter()
            one(configs[j])
            if r >= warmup:
                times[j].append((time.perf_counter() - t0) * 1e3)
    seg_len = n_tok + 1 + horizon
    rows = []
    for c, t, n_h in zip(configs, times, lengths, strict=True):
        through = c["grounding"].conditions_backbone
        memory = n_h if (c["k"] == 0 or through) else n_h + seg_len  # pairwise: H_t + one segment per layer
        rows.append(
            {
                "scheme": c["scheme"],
                "k": c["k"],
                "backbone_tokens": n_tok + (c["k"] * seg_len if through else 0),
                "memory_per_layer": memory,
                "median_ms": float(np.median(t)),
                "p10_ms": float(np.percentile(t, 10)),
                "p90_ms": float(np.percentile(t, 90)),
                "runs": len(t),
            }
        )
    for r in rows:
        base = next(
            b
            for b in rows
            if b["scheme"] == r["scheme"] and b["k"] == min(x["k"] for x in rows if x["scheme"] == r["scheme"])
        )
        r["vs_k1"] = r["median_ms"] / base["median_ms"]
    return {
        "rows": rows,
        "params": {
            "backbone": sum(p.numel() for p in backbone.parameters()),
            "head": sum(p.numel() for p in head.parameters()),
            "prompt": sum(p.numel() for p in prompt.parameters()),
        },
        "setup": {
            "backbone": backbone_kind,
            "threads": threads,
            "hidden": hidden,
            "layers": layers,
            "cross_layers": head.dit.n_cross,
            "heads": heads,
            "obs_tokens": n_tok,
            "feature_dim": backbone.feature_dim,
            "image_size": image_size,
            "cameras": len(CAMERAS),
            "horizon": horizon,
            "denoising_steps": steps,
            "batch": 1,
            "runs": runs,
            "warmup": warmup,
            "torch": torch.__version__,
            "machine": platform.processor() or platform.machine(),
        },
    }


def register(app: typer.Typer) -> None:
    @app.command("latency")
    def bench_latency(
        ks: str = typer.Option("1,2,4,8", help="Numbers of retrieved segments K."),
        runs: int = typer.Option(100, help="Timed rounds (every configuration once per round)."),
        warmup: int = typer.Option(10, help="Untimed rounds first."),
        threads: int = typer.Option(1, help="torch intra-op threads."),
        hidden: int = typer.Option(256, help="Head width (HeadSpec.hidden)."),
        layers: int = typer.Option(16, help="DiT blocks (8 cross-attend)."),
        heads: int = typer.Option(8, help="Attention heads."),
        image_size: int = typer.Option(96, help="Camera image side (two cameras, the UR5e twin's)."),
        state_dim: int = typer.Option(13, help="State dimension (UR5e: 13)."),
        action_dim: int = typer.Option(7, help="Action dimension (UR5e: 7)."),
        steps: int = typer.Option(4, help="Denoising steps."),
        backbone: str = typer.Option("tiny", help="Backbone kind, default options (tiny, efficientnet-lite0, ...)."),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the raw results here."),
    ) -> None:
        """Latency of one whole action chunk (backbone + head) for K segments, per grounding scheme."""
        k_list = sorted({int(k) for k in ks.split(",") if k.strip()})
        res = measure(
            k_list,
            runs=runs,
            warmup=warmup,
            threads=threads,
            hidden=hidden,
            layers=layers,
            heads=heads,
            image_size=image_size,
            state_dim=state_dim,
            action_dim=action_dim,
            horizon=16,
            steps=steps,
            backbone_kind=backbone,
        )
        console = Console(width=132)
        s, p = res["setup"], res["params"]
        table = Table(
            title=f"one action chunk, {s['backbone']} backbone + head: {s['denoising_steps']} Euler steps, batch 1, "
            f"{s['threads']} threads; backbone {p['backbone'] / 1e6:.2f} M, head {p['head'] / 1e6:.1f} M "
            f"params ({s['layers']} blocks, {s['cross_layers']} cross); {s['runs']} runs after "
            f"{s['warmup']} warm-up"
        )
        for col in ("scheme", "K", "backbone tokens", "memory/layer", "median ms", "p10 ms", "p90 ms", "x K=min"):
            table.add_column(col, justify="right")
        for r in res["rows"]:
            table.add_row(
                r["scheme"],
                str(r["k"]) if r["k"] else "–",
                str(r["backbone_tokens"]),
                str(r["memory_per_layer"]),
                f"{r['median_ms']:.2f}",
                f"{r['p10_ms']:.2f}",
                f"{r['p90_ms']:.2f}",
                f"{r['vs_k1']:.3f}",
            )
        console.print(table)
        lo, hi = min(k_list), max(k_list)
        by = {(r["scheme"], r["k"]): r for r in res["rows"]}
        ratios = {sc: by[(sc, hi)]["median_ms"] / by[(sc, lo)]["median_ms"] for sc in SCHEMES}
        flat = "within" if within(ratios["pairwise"]) else "NOT within"
        console.print(
            "; ".join(
                f"{sc} K={hi} / K={lo}: {r:.3f}" + (f" ({flat} ±{FLAT:.0%} of 1)" if sc == "pairwise" else "")
                for sc, r in ratios.items()
            )
        )
        res["pairwise_flat"] = {"ratio": ratios["pairwise"], "tolerance": FLAT, "within": within(ratios["pairwise"])}
        if json_out:
            json_out.write_text(json.dumps(res, indent=2))
