"""Pairwise grounding: appendix B's assignment table, its rule beyond K = 8, and the memory each
cross-attention layer gets."""

import re
from pathlib import Path

import pytest
import torch

from ravla.grounding.base import Memory, SegmentMemory
from ravla.grounding.concat import ConcatGrounding
from ravla.grounding.none import NoGrounding
from ravla.grounding.pairwise import ASSIGNMENT, PairwiseGrounding, assignment, assignment_rule

# Appendix B, table "Segment assignment patterns across different values of K", typed from the paper.
PAPER = {
    1: [1, 1, 1, 1, 1, 1, 1, 1],
    2: [2, 2, 2, 2, 1, 1, 1, 1],
    3: [3, 3, 2, 2, 2, 1, 1, 1],
    4: [4, 4, 3, 3, 2, 2, 1, 1],
    5: [5, 4, 3, 3, 2, 2, 1, 1],
    6: [6, 5, 4, 3, 2, 2, 1, 1],
    7: [7, 6, 5, 4, 3, 2, 1, 1],
    8: [8, 7, 6, 5, 4, 3, 2, 1],
}
TEX = Path(__file__).resolve().parents[3] / "shared" / "paper" / "ra-vla.tex"


def test_table_matches_appendix_b():
    for k in range(1, 9):
        assert assignment(k, 8) == PAPER[k], k
    assert ASSIGNMENT == PAPER


@pytest.mark.skipif(not TEX.is_file(), reason="paper source not beside the checkout")
def test_table_matches_the_paper_source():
    rows = dict(re.findall(r"^\s*(\d)\s*&\s*\[([\d,\s]+)\]", TEX.read_text(), flags=re.M))
    parsed = {int(k): [int(x) for x in v.split(",")] for k, v in rows.items()}
    assert parsed == PAPER


def test_rule_reproduces_the_table_and_extends_it():
    for k in range(1, 9):
        assert assignment_rule(k, 8) == PAPER[k]
    # K > 8: the 8 most relevant segments, once each, the most relevant highest
    assert assignment(12, 8) == [8, 7, 6, 5, 4, 3, 2, 1]
    # other layer counts: most relevant in the highest layers, every layer assigned
    assert assignment(2, 4) == [2, 2, 1, 1]
    assert assignment(3, 4) == [3, 2, 1, 1]
    assert assignment(1, 2) == [1, 1]


def _inputs(k: int, seg_len: int = 5):
    obs = Memory(torch.randn(2, 7, 4), torch.ones(2, 7, dtype=torch.bool))
    ctx = SegmentMemory(torch.randn(2, k, seg_len, 4), torch.ones(2, k, seg_len, dtype=torch.bool))
    return obs, ctx


def test_pairwise_memory_is_obs_plus_the_assigned_segment():
    obs, ctx = _inputs(3)
    mems = PairwiseGrounding(PairwiseGrounding.Options(k=3)).layer_memories(obs, ctx, 8)
    assert [m.length for m in mems] == [7 + 5] * 8
    for layer, rank in enumerate(PAPER[3]):
        assert torch.equal(mems[layer].tokens[:, :7], obs.tokens)
        assert torch.equal(mems[layer].tokens[:, 7:], ctx.tokens[:, rank - 1])


def test_memory_length_per_layer_vs_k():
    lengths = {}
    for k in (1, 2, 4, 8):
        obs, ctx = _inputs(k)
        lengths[("pairwise", k)] = {m.length for m in PairwiseGrounding().layer_memories(obs, ctx, 8)}
        lengths[("concat", k)] = {
            m.length for m in ConcatGrounding(ConcatGrounding.Options(route="head")).layer_memories(obs, ctx, 8)
        }
    assert all(lengths[("pairwise", k)] == {12} for k in (1, 2, 4, 8))
    assert [lengths[("concat", k)] for k in (1, 2, 4, 8)] == [{7 + 5 * k} for k in (1, 2, 4, 8)]


def test_none_ignores_context():
    obs, ctx = _inputs(2)
    assert all(m is obs for m in NoGrounding().layer_memories(obs, ctx, 4))
