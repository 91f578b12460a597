"""A small trained store on disk (zarr, toy-world demonstrations), its stages run as compose runs them
(``ravla.runner.run_stage``: fresh directory, manifest, swap), for the checkpoint and bundle tests."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
import toy_world as tw  # noqa: E402

TRAIN, HELD = ["reach-left", "reach-right"], ["visit-two"]
STAGES = ("pretrain", "encode", "fit-retriever", "fit-policy")
METHODS = [
    {"name": "vanilla", "grounding": {"kind": "none"}},
    {"name": "ra-vla", "grounding": {"kind": "pairwise", "k": 1}, "adherence": {}},
    {"name": "raea", "grounding": {"kind": "concat", "k": 1}},
]


def spec(pretrain_steps: int = 2, fit_policy_steps: int = 2):
    return tw.make_spec(TRAIN, HELD, steps=(pretrain_steps, 2, fit_policy_steps), methods=METHODS)


def make_store(root: Path):
    from ravla.data.normalize import compute_stats
    from ravla.store.zarr_store import ZarrStore

    store = ZarrStore(ZarrStore.Options(root=str(root)), name="toy")
    with store.writer():
        for t in TRAIN:
            for s in range(2):
                store.episodes.append(tw.demo(t, s))
        for t in HELD:
            for s in range(2):
                store.episodes.append(tw.demo(t, 10_000 + s, split="context"))
    store.update_manifest(normalization=compute_stats(store.episodes, store.episodes.select(split="train")))
    return store


def run(store, sp, stages=STAGES, **kw):
    from ravla.runner import run_stage

    return {name: run_stage(sp, store, name, embodiment=tw.ToyEmbodiment(), **kw) for name in stages}


def copy(store_path: Path, dest: Path):
    from ravla.store import open_store

    shutil.copytree(store_path, dest)
    return open_store(dest)


def obs_of(store, t: int = 3) -> dict:
    ep = store.episodes.get(store.episodes.select(split="context")[0])
    return {
        "images": {c: ep.image(c)[t] for c in ep.cameras},
        "state": ep.data["state"][t].copy(),
        "instruction": ep.meta.instruction,
    }


def flip(path: Path, offset: int) -> None:
    """Flip one bit of one byte of a file (counted from the end when ``offset`` < 0)."""
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    path.write_bytes(bytes(data))
