"""``ravla bench train``: training steps per second of the same action head on ``tiny`` (trained from
scratch with the head) and on a frozen backbone whose outputs are cached (``efficientnet-lite0``).

Timed per backbone, in one process with the same batch, head and threads:

* **pretrain** (the Vanilla VLA, ``ravla.stages.pretrain``'s step): for ``tiny`` the step decodes
  nothing (the images are in memory, as pretrain preloads them) but runs the backbone forward and
  backward with the head; for a frozen backbone the step reads cached features (computed once,
  timed as ``cache_s``) and trains the head alone;
* **fit-policy, RA-VLA** (pairwise grounding, K = 1, with L_adhere; ``ravla.stages.fit_policy``'s
  step): H_t and the retrieved segment's H' come from the cache for both backbones, so the two
  differ only in the number and width of the tokens the head cross-attends to;
* **fit-policy, RAEA** (``concat``, K = 1): the backbone's ``features`` runs over the query and the
  prompt every step — ``tiny``'s fusion transformer, a frozen backbone's identity.

Each is ``train`` of ``ravla.train.loop`` (AdamW, clipping) on ``samples`` random observations
(uint8 images of the UR5e twin's size, two cameras), ``warmup`` untimed steps then ``steps`` timed;
every (backbone, step) pair once per round, in a random order each round (load on a shared machine
then hits them alike), the median over ``rounds`` reported.
"""

from __future__ import annotations

import os
import platform
import time
from typing import Any

import numpy as np
import torch

from ravla.backbones.base import TokenBatch, feature_mask
from ravla.distributed import Shard
from ravla.policy.context import Context
from ravla.policy.head import DiTHead
from ravla.policy.losses import Batch, head_loss
from ravla.policy.prompt import PromptEncoder
from ravla.registry import registry
from ravla.spec import AdherenceSpec, HeadSpec, TrainSpec

CAMERAS = ("front", "wrist")
INSTRUCTIONS = ("open the drawer", "press the button", "push the block to the mark")
BACKBONES = ("tiny", "efficientnet-lite0")


def _timed(fn: Any, params: list[torch.nn.Parameter], steps: int, warmup: int, batch: int, n: int) -> float:
    """Steps per second of ``fn(ids, gen)`` under ``ravla.train.loop.train`` (warm-up steps untimed)."""
    from ravla.train.loop import train

    spec = TrainSpec(steps=warmup, batch_size=batch, lr=1e-4, threads=torch.get_num_threads())
    if warmup:
        train(params, spec, n, fn, seed=0)
    spec = TrainSpec(steps=steps, batch_size=batch, lr=1e-4, threads=torch.get_num_threads())
    t0 = time.perf_counter()
    train(params, spec, n, fn, seed=1)
    return steps / (time.perf_counter() - t0)


def parse_backbone(text: str) -> tuple[str, dict[str, Any]]:
    """``kind`` or ``kind/option=value/...`` (values read as YAML) → (kind, options)."""
    import yaml

    kind, *pairs = text.split("/")
    options = {}
    for p in pairs:
        key, _, value = p.partition("=")
        options[key.strip()] = yaml.safe_load(value)
    return kind.strip(), options


JOBS = ("pretrain", "fit_policy_ra_vla", "fit_policy_raea")
Job = tuple[Any, list[torch.nn.Parameter], Any]  # step fn(ids, gen), trained parameters, mode setter


def prepare_backbone(
    kind: str,
    *,
    samples: int,
    head_spec: HeadSpec,
    image_size: int,
    state_dim: int,
    action_dim: int,
    seed: int = 0,
) -> tuple[dict[str, Any], dict[str, Job]]:
    """One backbone's cache (built and timed here) and its three training steps."""
    torch.manual_seed(seed)
    reg = registry()
    name, options = parse_backbone(kind)
    backbone = reg.build(
        "backbones",
        reg.options("backbones", {"kind": name, **options}, where="--backbones"),
        cameras=list(CAMERAS),
        image_size=(image_size, image_size),
    )
    backbone.prepare()
    frozen = bool(backbone.frozen)
    # a frozen encoder with a trained part (efficientnet-lite0's fusion stage): pretrain trains
    # that part with the head, on the cached tokens
    fused = frozen and backbone.trains_features
    rng = np.random.default_rng(seed)
    images = {
        c: torch.from_numpy(rng.integers(0, 256, (samples, image_size, image_size, 3), dtype=np.uint8)) for c in CAMERAS
    }
    instructions = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(samples)]
    h_len = head_spec.horizon
    states = torch.randn(samples, state_dim)
    chunks = torch.randn(samples, h_len, action_dim)
    cmask = torch.ones(samples, h_len, dtype=torch.bool)
    # the cache: every sample's tokens and features, once, no grad (what pretrain / encode store)
    t0 = time.perf_counter()
    backbone.eval()
    toks, tmask, feats = [], [], []
    with torch.no_grad():
        for s in range(0, samples, 64):
            sl = slice(s, min(s + 64, samples))
            tb, f, _ = backbone({c: v[sl] for c, v in images.items()}, instructions[sl])
            toks.append(tb.tokens)
            tmask.append(tb.mask)
            feats.append(f)
            is_text = tb.is_text
    tokens, token_mask, features = torch.cat(toks), torch.cat(tmask), torch.cat(feats)
    cache_s = time.perf_counter() - t0
    head = DiTHead(head_spec, feature_dim=backbone.feature_dim, state_dim=state_dim, action_dim=action_dim)
    none = reg.build("grounding", reg.options("grounding", {"kind": "none"}, where="g"))
    pairwise = reg.build("grounding", reg.options("grounding", {"kind": "pairwise", "k": 1}, where="g"))
    concat = reg.build("grounding", reg.options("grounding", {"kind": "concat", "k": 1}, where="g"))
    head_params = [p for p in head.parameters() if p.requires_grad]
    bb_params = [p for p in backbone.parameters() if p.requires_grad]
    out: dict[str, Any] = {
        "backbone": kind,
        "frozen": frozen,
        "tokens": list(tokens.shape[1:]),
        "features": list(features.shape[1:]),
        "cache_s": round(cache_s, 3),
        "cache_bytes_per_sample": int((tokens.nbytes + features.nbytes + token_mask.nbytes) / samples),
        "params": {
            "backbone": sum(p.numel() for p in backbone.parameters()),
            "trained_backbone": sum(p.numel() for p in bb_params),
        },
    }

    def full(ids: np.ndarray) -> Batch:
        return Batch(features[ids], feature_mask(features[ids]), states[ids], chunks[ids], cmask[ids])

    def pretrain_step(ids: np.ndarray, gen: torch.Generator) -> dict[str, torch.Tensor]:
        if fused:
            h, m = backbone.features(TokenBatch(tokens[ids], token_mask[ids], is_text))
            batch = Batch(h, m, states[ids], chunks[ids], cmask[ids])
        elif frozen:
            batch = full(ids)
        else:
            _, h, m = backbone({c: v[ids] for c, v in images.items()}, [instructions[i] for i in ids])
            batch = Batch(h, m, states[ids], chunks[ids], cmask[ids])
        return head_loss(head, none, batch, None, generator=gen, shard=Shard(0, len(ids), len(ids)))

    def pretrain_mode() -> None:
        if not frozen or fused:  # tiny trains with the head in pretrain; a fusion stage too
            backbone.train()
            for p in bb_params:
                p.requires_grad_(True)

    def frozen_mode() -> None:
        backbone.eval().requires_grad_(False)  # frozen after pretrain, for every backbone

    trained = [] if frozen and not fused else bb_params
    jobs: dict[str, Job] = {"pretrain": (pretrain_step, head_params + trained, pretrain_mode)}

    def context(ids: np.ndarray, gen: np.random.Generator, with_tokens: bool) -> Context:
        other = torch.from_numpy(gen.integers(0, samples, size=(len(ids), 1)))
        return Context(
            features[other],
            states[other],
            chunks[other],
            cmask[other],
            torch.ones(len(ids), 1, dtype=torch.bool),
            torch.rand(len(ids)),
            tokens[other] if with_tokens else None,
            token_mask[other] if with_tokens else None,
        )

    pick = np.random.default_rng(seed + 1)
    adherence = AdherenceSpec()

    def ra_vla_step(ids: np.ndarray, gen: torch.Generator) -> dict[str, torch.Tensor]:
        c, rc = context(ids, pick, False), context(ids, pick, False)
        return head.loss(pairwise, full(ids), c, rc, adherence, generator=gen, shard=Shard(0, len(ids), len(ids)))

    jobs["fit_policy_ra_vla"] = (ra_vla_step, head_params, frozen_mode)
    prompt = PromptEncoder(backbone.token_dim, state_dim, action_dim, h_len)

    def raea_step(ids: np.ndarray, gen: torch.Generator) -> dict[str, torch.Tensor]:
        c = context(ids, pick, True)
        f, m = backbone.features(concat.backbone_input(TokenBatch(tokens[ids], token_mask[ids], is_text), c, prompt))
        batch = Batch(f, m, states[ids], chunks[ids], cmask[ids])
        return head.loss(concat, batch, c, None, None, generator=gen, shard=Shard(0, len(ids), len(ids)))

    jobs["fit_policy_raea"] = (raea_step, head_params + list(prompt.parameters()), frozen_mode)
    out["params"]["head"] = sum(p.numel() for p in head_params)
    return out, jobs


def measure(
    backbones: list[str], *, batch: int, steps: int, warmup: int, rounds: int = 1, seed: int = 0, **kw: Any
) -> dict[str, Any]:
    """Every (backbone, step) pair timed once per round, in a random order each round, so that load
    on the machine hits them alike; per pair the median steps/s over the rounds (and every round's)."""
    load_start = os.getloadavg()
    prepared = [prepare_backbone(k, seed=seed, **kw) for k in backbones]
    samples = kw["samples"]
    pairs = [(i, job) for i in range(len(prepared)) for job in JOBS]
    times: dict[tuple[int, str], list[float]] = {p: [] for p in pairs}
    order = np.random.default_rng(seed)
    for _ in range(rounds):
        for j in order.permutation(len(pairs)):
            i, job = pairs[j]
            fn, params, mode = prepared[i][1][job]
            mode()
            times[(i, job)].append(_timed(fn, params, steps, warmup, batch, samples))
    rows = []
    for i, (out, _) in enumerate(prepared):
        for job in JOBS:
            out[f"{job}_steps_per_s"] = float(np.median(times[(i, job)]))
            out[f"{job}_rounds"] = [round(t, 3) for t in times[(i, job)]]
            # against the first backbone, round by round (the two timed close together), then the median
            ratios = np.asarray(times[(i, job)]) / np.asarray(times[(0, job)])
            out[f"{job}_vs_first"] = float(np.median(ratios))
        rows.append(out)
    hs: HeadSpec = kw["head_spec"]
    return {
        "rows": rows,
        "setup": {
            "threads": torch.get_num_threads(),
            "rounds": rounds,
            "batch": batch,
            "samples": samples,
            "steps": steps,
            "warmup": warmup,
            "head": hs.model_dump(mode="json"),
            "image_size": kw["image_size"],
            "cameras": len(CAMERAS),
            "torch": torch.__version__,
            "machine": platform.processor() or platform.machine(),
            "load_average": {"start": list(load_start), "end": list(os.getloadavg())},
        },
    }
