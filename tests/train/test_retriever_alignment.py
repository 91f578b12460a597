"""The behavioural alignment loss works: on held-out tasks' demonstrations of the UR5e twin, the
trained action-aware retriever finds the DTW-aligned segment more often than the same retriever
untrained (DESIGN.md §9's alignment accuracy, over every ordered pair of context demonstrations)."""

import numpy as np
import pytest
import torch

from ravla.data.dtw import aligned_pairs
from ravla.policy import checkpoint
from ravla.registry import registry
from ravla.retrievers.alignment import alignment_accuracy
from ravla.train.encode import load_split
from ravla.train.fit_retriever import embed_all, episode_segments
from ravla.train.segments import episode_actions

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
                    pairs = aligned_pairs(episode_actions(episodes, a), episode_actions(episodes, b),
                                          split["t"][by_ep[a]], split["t"][by_ep[b]])
                    accs.append(alignment_accuracy(keys[by_ep[a]], keys[by_ep[b]], pairs, tolerance))
    return float(np.mean(accs)), len(accs)


def test_trained_retriever_aligns_better_than_untrained(ur5e_run):
    store, spec = ur5e_run["store"], ur5e_run["spec"]
    split = load_split(store.stage_dir("encode") / "context")
    trained = store.read_buffer("context").keys
    cams = checkpoint.load(store.stage_dir("pretrain") / "backbone.pt")["cameras"]
    results = {}
    for seed in (0, 1, 2):  # untrained: several initialisations, the best of them
        torch.manual_seed(seed)
        r = registry().build("retrievers", spec.retriever, token_dim=split["tokens"].shape[-1], cameras=cams).eval()
        results[seed] = mean_accuracy(embed_all(r, store.episodes, split, cams), split, store.episodes, 0)[0]
    acc_trained, n_pairs = mean_accuracy(trained, split, store.episodes, 0)
    assert n_pairs == 3 * 6
    assert acc_trained > max(results.values()) + 0.05, (acc_trained, results)
    print("alignment accuracy (tolerance 0): trained", acc_trained, "untrained", results)
