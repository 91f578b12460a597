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
such as ``efficientnet-lite0``; the head the default ``HeadSpec``. That mode is **synthetic**: an
untrained model of the given size, not the quickstart's or any store's (its output says so).

``ravla bench latency STORE --method M`` times the trained policy instead (``measure_store``):
``policy.infer`` of ``ravla.load_policy(STORE, M)`` as served, i.e. the backbone, the retrieval (the
query key, the top-K search over the store's context buffer, the gather) and the head with the
method's own K and denoising steps, on a real observation: the first frame of the store's first
context (held-out) demonstration, with its instruction. Several ``--method`` run interleaved, each
once per round in a random order. Medians with p10 / p90 over ``runs`` calls after ``warmup``, the
retrieval's share from the policy's own timing.
"""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ravla.errors import RavlaError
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
SCHEMES: dict[str, type[PairwiseGrounding | ConcatGrounding | RiclGrounding]] = {
    "pairwise": PairwiseGrounding,
    "concat": ConcatGrounding,
    "ricl": RiclGrounding,
}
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
    configs: list[dict[str, Any]] = [{"scheme": "none", "k": 0, "grounding": NoGrounding(), "ctx": None}]
    for scheme, cls in SCHEMES.items():
        for k in ks:
            ctx = _context(k, n_tok, backbone.token_dim, backbone.feature_dim, state_dim, action_dim, horizon)
            options: Any = cls.Options(k=k)  # each class's own (mypy would join the three into their base)
            grounding = cls(options)
            configs.append({"scheme": scheme, "k": k, "grounding": grounding, "ctx": ctx})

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
    rows: list[dict[str, Any]] = []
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
    for row in rows:
        base = next(
            b
            for b in rows
            if b["scheme"] == row["scheme"] and b["k"] == min(x["k"] for x in rows if x["scheme"] == row["scheme"])
        )
        row["vs_k1"] = row["median_ms"] / base["median_ms"]
    return {
        "mode": "synthetic",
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


def _stats(ms: list[float]) -> dict[str, float]:
    return {
        "median_ms": float(np.median(ms)),
        "p10_ms": float(np.percentile(ms, 10)),
        "p90_ms": float(np.percentile(ms, 90)),
    }


def real_observation(store: Any, cameras: list[str], *, frame: int = 0) -> tuple[dict[str, Any], dict[str, Any]]:
    """(observation, where it is from): ``frame`` of the store's first context (held-out) demonstration,
    else of its first episode, as ``policy.infer`` takes it."""
    context = store.episodes.select(split="context")
    if not context and not len(store.episodes):
        raise RavlaError("the store has no episodes to take an observation from", where="STORE")
    i = context[0] if context else 0
    ep = store.episodes.get(i, keys=["state", *(f"image.{c}" for c in cameras)])
    t = min(frame, len(ep.data["state"]) - 1)
    obs = {
        "images": {c: np.asarray(ep.data[f"image.{c}"][t]) for c in cameras},
        "state": np.asarray(ep.data["state"][t], dtype=np.float32),
        "instruction": ep.meta.instruction,
    }
    return obs, {"episode": int(i), "frame": int(t), "task": ep.meta.task, "split": ep.meta.split}


def measure_store(
    target: str, methods: list[str], *, runs: int, warmup: int, threads: int, device: str = "auto", seed: int = 0
) -> dict[str, Any]:
    """Latency of the trained ``methods`` of ``target`` (a store directory or URL, or the spec YAML
    that made it): whole ``policy.infer`` calls on a real observation (see the module doc), every
    method once per round in a random order, so that load on the machine hits them alike."""
    from ravla.policy.load import load_policy, trained_methods
    from ravla.store import open_store

    if runs < 1:
        raise RavlaError("--runs must be at least 1", where="--runs")
    torch.set_num_threads(threads)
    if target.endswith((".yaml", ".yml")):
        from ravla.spec import load_spec

        store = open_store(load_spec(Path(target)))
    else:
        store = open_store(target)
    have = trained_methods(store)
    wrong = [m for m in methods if m not in have]
    if not methods or wrong:
        listed = ", ".join(have) or "none (run ravla compose SPEC --until fit-policy)"
        what = f"no trained method '{wrong[0]}'" if wrong else "which method? give one with --method"
        raise RavlaError(f"{what}; trained in {target}: {listed}", where="--method")
    policies = {m: load_policy(store, m, threads=threads, device=device) for m in dict.fromkeys(methods)}
    cameras = list(next(iter(policies.values())).backbone.cameras)
    obs, source = real_observation(store, cameras)
    total: dict[str, list[float]] = {m: [] for m in policies}
    retrieval: dict[str, list[float]] = {m: [] for m in policies}
    rng = np.random.default_rng(seed)
    names = list(policies)
    for r in range(warmup + runs):
        for j in rng.permutation(len(names)):
            m = names[j]
            t0 = time.perf_counter()
            out = policies[m].infer(obs)  # actions come back as numpy: a GPU chunk is finished then
            if r >= warmup:
                total[m].append((time.perf_counter() - t0) * 1e3)
                retrieval[m].append(out["timing"]["retrieval_s"] * 1e3)
    rows = []
    for m, policy in policies.items():
        meta = policy.metadata()
        head_spec = getattr(policy.head, "spec", None)
        parts = [{"part": "whole chunk (policy.infer)", **_stats(total[m])}]
        if policy.k:
            rest = [a - b for a, b in zip(total[m], retrieval[m], strict=True)]
            parts += [
                {"part": "retrieval (key, top-K, gather)", **_stats(retrieval[m])},
                {"part": "backbone + head (the rest)", **_stats(rest)},
            ]
        rows.append(
            {
                "method": m,
                "grounding": (meta.get("grounding") or {}).get("kind"),
                "k": int(meta.get("k", 0)),
                "buffer": meta.get("buffer") if policy.k else None,
                "buffer_segments": int(meta.get("buffer_segments", 0)) if policy.k else 0,
                "horizon": int(meta["horizon"]),
                "denoising_steps": int(meta["denoising_steps"]),
                "head_layers": getattr(head_spec, "layers", None),
                "head_hidden": getattr(head_spec, "hidden", None),
                "params": {
                    "backbone": sum(p.numel() for p in policy.backbone.parameters()),
                    "head": sum(p.numel() for p in policy.head.parameters()),
                },
                "parts": parts,
                "device": str(policy.device),
            }
        )
    return {
        "mode": "trained",
        "store": target,
        "rows": rows,
        "setup": {
            "cameras": cameras,
            "image_shape": list(next(iter(obs["images"].values())).shape) if cameras else [],
            "observation": source,
            "threads": threads,
            "runs": runs,
            "warmup": warmup,
            "torch": torch.__version__,
            "machine": platform.processor() or platform.machine(),
        },
    }
