"""The behavioural alignment loss works: on *unseen* demonstrations of the train tasks (UR5e twin,
in no stage's input), the trained action-aware retriever finds the DTW-aligned segment (±1 stride,
docs/evaluation.md) more often than the same retriever untrained — over every ordered pair of
demonstrations of a task, against the best of three untrained initialisations."""

import numpy as np
import pytest
import torch

from ravla.data.dtw import aligned_pairs
from ravla.policy import checkpoint
from ravla.registry import registry
from ravla.retrievers.alignment import alignment_accuracy
from ravla.stages.encode import encode_segments, load_backbone
from ravla.stages.fit_retriever import embed_all, episode_segments
from ravla.store.cache import load_split
from ravla.store.segments import episode_actions, segments_of

pytestmark = pytest.mark.slow


def mean_accuracy(keys, split, episodes, tolerance):
    by_ep = episode_segments(split)
    by_task = {}
    for e, rows in by_ep.items():
        by_task.setdefault(str(split["task"][rows[0]]), []).append(e)
    accs = []
    for eps in by_task.values():
        for a in eps:
            for b in eps:
                if a != b:
                    pairs = aligned_pairs(
                        episode_actions(episodes, a),
                        episode_actions(episodes, b),
                        split["t"][by_ep[a]],
                        split["t"][by_ep[b]],
                    )
                    accs.append(alignment_accuracy(keys[by_ep[a]], keys[by_ep[b]], pairs, tolerance))
    return float(np.mean(accs)), len(accs)


def test_trained_retriever_aligns_better_than_untrained(ur5e_run):
    store, spec = ur5e_run["store"], ur5e_run["spec"]
    backbone, payload = load_backbone(store)
    cams = payload["cameras"]
    probe = encode_segments(backbone, store.episodes, segments_of(store.episodes, ur5e_run["probe"], 16, 4))
    r_ckpt = checkpoint.load(store.stage_dir("fit-retriever") / "default.safetensors")
    trained = checkpoint.build_plugin(r_ckpt, token_dim=r_ckpt["token_dim"], cameras=cams)
    untrained = []
    for seed in (0, 1, 2):
        torch.manual_seed(seed)
        untrained.append(
            registry().build("retrievers", spec.retriever, token_dim=r_ckpt["token_dim"], cameras=cams).eval()
        )
    acc, n_pairs = mean_accuracy(embed_all(trained, store.episodes, probe, cams), probe, store.episodes, 1)
    base = [mean_accuracy(embed_all(r, store.episodes, probe, cams), probe, store.episodes, 1)[0] for r in untrained]
    assert n_pairs >= 8
    assert acc > max(base) + 0.05, (acc, base)
    # held-out tasks (the context demonstrations): reported, not asserted — 18 training demonstrations
    # are too few for a reliable margin there
    ctx = load_split(store.stage_dir("encode") / "context")
    held = mean_accuracy(store.read_buffer("context").keys, ctx, store.episodes, 1)[0]
    held_base = [mean_accuracy(embed_all(r, store.episodes, ctx, cams), ctx, store.episodes, 1)[0] for r in untrained]
    print(
        f"alignment accuracy ±1: unseen demos trained {acc:.3f} untrained {base}; "
        f"held-out tasks trained {held:.3f} untrained {held_base}"
    )
