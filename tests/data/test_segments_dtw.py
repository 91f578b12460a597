"""Slicing (appendix B) and DTW behavioural pairs."""

from __future__ import annotations

import numpy as np

from ravla.data.dtw import aligned_pairs, warping_path
from ravla.data.segments import segment_starts, slice_chunks


def test_segments_every_stride_with_padding_masked():
    starts = segment_starts(30, horizon=16, stride=4)
    assert starts.tolist() == [0, 4, 8, 12, 16, 20, 24, 28]
    actions = np.arange(30, dtype=np.float32)[:, None].repeat(2, 1)
    chunks, mask = slice_chunks(actions, starts, 16)
    assert chunks.shape == (8, 16, 2) and mask.shape == (8, 16)
    assert mask[0].all() and mask[3].all() and not mask[4].all()
    assert mask[7].sum() == 2 and chunks[7, 1, 0] == 29 and chunks[7, 15, 0] == 29  # padded with the last action
    assert chunks[2, 0, 0] == 8 and chunks[2, 15, 0] == 23


def test_dtw_pairs_follow_the_behaviour_not_the_clock():
    # demo b is demo a slowed down 2x: DTW must pair a's step t with b's step ~2t
    t = np.linspace(0, 1, 60)
    a = np.stack([np.sin(4 * t), np.cos(3 * t), t], 1)
    tb = np.linspace(0, 1, 120)
    b = np.stack([np.sin(4 * tb), np.cos(3 * tb), tb], 1) + 0.01
    path = warping_path(a, b)
    assert path[0].tolist() == [0, 0] and path[-1].tolist() == [59, 119]
    pairs = aligned_pairs(a, b, segment_starts(60, 16, 4), segment_starts(120, 16, 4))
    # a's segment k starts at 4k; b's aligned segment should start near 8k, i.e. index ~2k
    for k, j in pairs:
        assert abs(j - 2 * k) <= 1, (k, j)
    # a naive clock alignment (same index) would be wrong for the later segments
    assert (pairs[:, 1] != pairs[:, 0]).sum() > len(pairs) // 2
