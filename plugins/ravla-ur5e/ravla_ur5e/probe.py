"""How precisely a backbone's image tokens locate a task's focus objects: an attention probe.

    python -m ravla_ur5e.probe --backbone 'efficientnet-lite0' \\
        --backbone 'efficientnet-lite0 blocks=5' --seeds 60

For each task (default: the twin's ``train-extra`` group) ``--seeds`` task instances are reset from
``--first-seed`` and each camera rendered at ``--image-size``, as an episode's first frame. Every
``--backbone`` (a kind and ``option=value`` pairs, values in YAML) turns the frames into its image
tokens (``Backbone.tokens``; the ``--camera``'s block, text left out). An :class:`AttentionProbe`
(learned queries over the patch tokens reading out the attended patch centres, mapped linearly to
x, y) is trained on them to give each focus body's (``TaskDef.focus``: the object and its goal)
table position, and scored by 5-fold cross-validation over the instances of each task. A
``pixels`` reference is the same probe on the image cut into ``--pixels-side``² patches of raw
RGB. Output: one line per task, body and backbone (the probe's root-mean-square error in mm beside
the spread of the positions, the error of always answering their mean), the mean ratio of the two
per backbone, then one JSON line.

What it measures: how much of where an object is survives in the tokens at the start of an
episode, in a form cross-attention can read: the part of a task a policy must get from the
images. It is a proxy (one frame, a small probe, few instances) that costs one encoder pass per
frame instead of a training run; compare backbones on the same instances, not across tasks.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
import torch
import yaml

from ravla.errors import RavlaError
from ravla.registry import registry
from ravla_ur5e.embodiment import CAMERAS, UR5e
from ravla_ur5e.env import SimEnv
from ravla_ur5e.tasks import TASKS, TRAIN_EXTRA

FOLDS = 5


def first_frames(task: str, seeds: range, image_size: int) -> tuple[dict[str, np.ndarray], np.ndarray, str]:
    """The instances' first frames per camera (S, H, W, 3), their focus bodies' x, y (S, bodies, 2)
    and the task's instruction."""
    emb = UR5e(UR5e.Options(image_size=image_size, cameras=list(CAMERAS)))
    frames: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}
    where, instruction = [], ""
    for seed in seeds:
        env = emb.make_env(task, seed)
        assert isinstance(env, SimEnv)
        try:
            obs = env.reset()
            for c in CAMERAS:
                frames[c].append(obs["images"][c])
            where.append([env.body_pos(b)[:2] for b in TASKS[task].focus])
            instruction = obs["instruction"]
        finally:
            env.close()
    return {c: np.stack(f) for c, f in frames.items()}, np.asarray(where, dtype=np.float64), instruction


def parse_backbone(text: str) -> dict[str, Any]:
    """'kind a=1 b=x' → {'kind': 'kind', 'a': 1, 'b': 'x'} (values read as YAML)."""
    kind, *pairs = text.split()
    section: dict[str, Any] = {"kind": kind}
    for pair in pairs:
        key, eq, value = pair.partition("=")
        if not eq or not key:
            raise RavlaError(f"expected option=value, got {pair!r}", where=f"--backbone {text!r}")
        section[key] = yaml.safe_load(value)
    return section


def token_features(
    section: dict[str, Any], frames: dict[str, np.ndarray], instruction: str, image_size: int, camera: str
) -> np.ndarray:
    """(S, P, D): the backbone's image tokens of ``camera`` (its block of the image tokens, which
    come camera by camera) for each instance's frames."""
    reg = registry()
    spec = reg.options("backbones", section, where=f"--backbone {section['kind']}")
    backbone = reg.build("backbones", spec, cameras=list(CAMERAS), image_size=(image_size, image_size))
    backbone.prepare()
    backbone.eval()
    out = []
    n = len(next(iter(frames.values())))
    with torch.no_grad():
        for i in range(0, n, 32):
            images = {c: torch.as_tensor(f[i : i + 32]) for c, f in frames.items()}
            tb = backbone.tokens(images, [instruction] * len(images[CAMERAS[0]]))
            img = tb.tokens[:, ~tb.is_text]
            per = img.shape[1] // len(CAMERAS)
            k = CAMERAS.index(camera)
            out.append(img[:, k * per : (k + 1) * per].numpy())
    return np.concatenate(out)


def pixel_patches(frames: np.ndarray, side: int) -> np.ndarray:
    """(S, side², D): one camera's image cut into side × side patches, each its RGB in [0, 1]
    area-resized to 4 × 4 and flattened (D = 48)."""
    x = torch.as_tensor(frames).permute(0, 3, 1, 2).float() / 255.0
    x = torch.nn.functional.adaptive_avg_pool2d(x, 4 * side)  # (S, 3, 4·side, 4·side)
    s = len(x)
    x = x.reshape(s, 3, side, 4, side, 4).permute(0, 2, 4, 1, 3, 5)  # (S, row, col, 3, 4, 4)
    return x.reshape(s, side * side, 48).numpy()


def centres(p: int) -> np.ndarray:
    """(p, 2): x, y in (−1, 1) of the patch centres of a square row-major map of p patches."""
    side = int(round(p**0.5))
    if side * side != p:
        raise RavlaError(f"the probe reads a square patch map; a camera has {p} tokens", where="--backbone")
    g = (np.arange(side) + 0.5) / side * 2 - 1
    gy, gx = np.meshgrid(g, g, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


class AttentionProbe(torch.nn.Module):
    """``heads`` learned queries per target body over a camera's patch tokens; each reads out its
    attention-weighted patch centre, and a linear map of those gives x, y: what a head's
    cross-attention can do with the tokens (find the object by what its patch looks like, read
    where that patch is). Several queries, because one alone often settles on avoiding the object."""

    def __init__(self, dim: int, bodies: int, heads: int = 8):
        super().__init__()
        self.query = torch.nn.Linear(dim, bodies * heads)
        self.out = torch.nn.Linear(2 * bodies * heads, 2 * bodies)

    def forward(self, tokens: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        a = torch.softmax(self.query(tokens), dim=1)  # (S, P, bodies·heads)
        return self.out(torch.einsum("sph,pf->shf", a, centres).flatten(1))  # (S, bodies·2)


def attention_rmse(
    tokens: np.ndarray, centres: np.ndarray, y: np.ndarray, steps: int = 500, seed: int = 0
) -> np.ndarray:
    """Cross-validated :class:`AttentionProbe` from patch tokens (S, P, D) with patch centres (P, 2)
    to y (S, bodies·2): the RMSE per target column (Adam at 0.01, full batch, a fixed number of
    steps, targets standardised on each fold's training part)."""
    s = len(tokens)
    folds = np.array_split(np.random.default_rng(seed).permutation(s), FOLDS)
    sq = np.zeros(y.shape[1])
    x_all, c = torch.as_tensor(tokens, dtype=torch.float32), torch.as_tensor(centres, dtype=torch.float32)
    for f, test in enumerate(folds):
        train = np.setdiff1d(np.arange(s), test)
        ym, ys = y[train].mean(0), y[train].std(0) + 1e-6
        yt = torch.as_tensor((y[train] - ym) / ys, dtype=torch.float32)
        torch.manual_seed(seed * 100 + f)
        probe = AttentionProbe(tokens.shape[-1], y.shape[1] // 2)
        opt = torch.optim.Adam(probe.parameters(), lr=1e-2)
        for _ in range(steps):
            loss = ((probe(x_all[train], c) - yt) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            pred = probe(x_all[test], c).numpy() * ys + ym
        sq += ((pred - y[test]) ** 2).sum(0)
    return np.sqrt(sq / s)


def measure(
    tasks: list[str], backbones: list[str], seeds: int, first_seed: int, image_size: int, pixels_side: int, camera: str
) -> list[dict[str, Any]]:
    rows = []
    for task in tasks:
        frames, where, instruction = first_frames(task, range(first_seed, first_seed + seeds), image_size)
        y = where.reshape(len(where), -1) * 1000.0  # mm
        spread = np.sqrt(((y - y.mean(0)) ** 2).mean(0))
        feats = {f"pixels {pixels_side}x{pixels_side}": pixel_patches(frames[camera], pixels_side)}
        for text in backbones:
            feats[text] = token_features(parse_backbone(text), frames, instruction, image_size, camera)
        for name, x in feats.items():
            rmse = attention_rmse(x, centres(x.shape[1]), y)
            for b, body in enumerate(TASKS[task].focus):
                sl = slice(2 * b, 2 * b + 2)
                rows.append(
                    {
                        "task": task,
                        "body": body,
                        "backbone": name,
                        "tokens": int(x.shape[1]),
                        "width": int(x.shape[2]),
                        "rmse_mm": round(float(np.sqrt((rmse[sl] ** 2).mean())), 1),
                        "spread_mm": round(float(np.sqrt((spread[sl] ** 2).mean())), 1),
                    }
                )
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m ravla_ur5e.probe", description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(TRAIN_EXTRA), help="task ids (default: train-extra)")
    p.add_argument(
        "--backbone",
        action="append",
        default=[],
        help="a backbone kind and option=value pairs, e.g. 'efficientnet-lite0 blocks=5' (repeatable)",
    )
    p.add_argument("--seeds", type=int, default=60, help="task instances per task")
    p.add_argument("--first-seed", type=int, default=0, help="the first instance's seed")
    p.add_argument("--image-size", type=int, default=96, help="the embodiment's image_size")
    p.add_argument("--pixels-side", type=int, default=12, help="patches per side of the pixels reference")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the probes are small: 1 is fastest)")
    p.add_argument("--camera", choices=CAMERAS, default=CAMERAS[0], help="the camera whose tokens are probed")
    a = p.parse_args(argv)
    unknown = [t for t in a.tasks if t not in TASKS]
    if unknown:
        p.exit(2, f"error: unknown task(s) {', '.join(unknown)}; tasks: {', '.join(TASKS)}\n")
    if a.seeds < 2 * FOLDS:
        p.exit(2, f"error: --seeds: at least {2 * FOLDS} instances for a {FOLDS}-fold probe, got {a.seeds}\n")
    torch.set_num_threads(a.threads)
    try:
        for text in a.backbone:  # every spec checked before a frame is rendered
            section = parse_backbone(text)
            registry().options("backbones", section, where=f"--backbone {section['kind']}")
        start = time.perf_counter()
        rows = measure(a.tasks, a.backbone, a.seeds, a.first_seed, a.image_size, a.pixels_side, a.camera)
    except RavlaError as exc:
        p.exit(2, f"error: {exc}\n")
    print(
        f"attention probe of focus-body x, y from first-frame {a.camera} tokens: "
        f"{a.seeds} instances per task, {FOLDS}-fold"
    )
    for r in rows:
        print(
            f"{r['task']:14s} {r['body']:12s} {r['backbone']:40s} {r['rmse_mm']:6.1f} mm "
            f"(spread {r['spread_mm']:5.1f}; {r['tokens']} tokens of width {r['width']})"
        )
    names = list(dict.fromkeys(r["backbone"] for r in rows))
    moving = [r for r in rows if r["spread_mm"] >= 1.0]  # bodies every instance puts in one place say nothing
    means = {
        n: round(float(np.mean([r["rmse_mm"] / r["spread_mm"] for r in moving if r["backbone"] == n])), 3)
        for n in names
    }
    for n, m in means.items():
        print(f"mean error / spread  {n:40s} {m:.3f}")
    print(f"({time.perf_counter() - start:.0f} s)")
    print(
        json.dumps(
            {"seeds": a.seeds, "first_seed": a.first_seed, "image_size": a.image_size, "means": means, "rows": rows}
        )
    )


if __name__ == "__main__":
    main()
