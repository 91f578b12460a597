"""The action head: cost per cross-attention layer vs K, masks, the informed prior, K/V caching,
RICL's interpolation."""

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from ravla.grounding.concat import ConcatGrounding
from ravla.grounding.none import NoGrounding
from ravla.grounding.pairwise import PairwiseGrounding
from ravla.grounding.prior import retrieved_mean
from ravla.grounding.ricl import RiclGrounding
from ravla.policy.context import Context
from ravla.policy.head import DiTHead, timestep_embedding
from ravla.spec import HeadSpec, PriorSpec

torch.set_num_threads(1)
T, D, S, A, H = 6, 16, 3, 2, 16


def head(layers=16, **kw):
    torch.manual_seed(0)
    return DiTHead(HeadSpec(layers=layers, hidden=32, heads=2, **kw), feature_dim=D, state_dim=S, action_dim=A).eval()


def context(k, b=1, seed=1):
    g = torch.Generator().manual_seed(seed)
    return Context(
        torch.randn(b, k, T, D, generator=g),
        torch.randn(b, k, S, generator=g),
        torch.randn(b, k, H, A, generator=g),
        torch.ones(b, k, H, dtype=torch.bool),
        torch.ones(b, k, dtype=torch.bool),
        torch.rand(b, generator=g),
    )


def obs(b=1):
    g = torch.Generator().manual_seed(2)
    return torch.randn(b, T, D, generator=g), torch.randn(b, S, generator=g)


def per_layer_flops(h, grounding, k):
    """FLOPs of each cross-attention layer for one denoising step: its K/V projection + the block."""
    f, s = obs()
    ctx = context(k)
    memories = grounding.layer_memories(h.obs_memory(f), h.segment_memory(ctx), h.dit.n_cross)
    x = torch.randn(1, 1 + H, 32)
    temb = torch.randn(1, 32)
    out = []
    with torch.no_grad(), sdpa_kernel(SDPBackend.MATH):  # the math kernel, whose matmuls the counter sees
        for i, mem in zip(h.dit.cross_blocks, memories, strict=True):
            with FlopCounterMode(display=False) as fc:
                block = h.dit.blocks[i]
                block(x, temb, block.attn.kv(mem.tokens, mem.mask))
            out.append(fc.get_total_flops())
    return out


def test_pairwise_cost_per_layer_does_not_grow_with_k():
    h = head()
    assert h.dit.n_cross == 8
    pair = {k: per_layer_flops(h, PairwiseGrounding(PairwiseGrounding.Options(k=k)), k) for k in (1, 2, 4, 8)}
    conc = {k: per_layer_flops(h, ConcatGrounding(ConcatGrounding.Options(k=k, route="head")), k) for k in (1, 2, 4, 8)}
    for k in (2, 4, 8):
        assert pair[k] == pair[1]
    # concatenation grows: every layer attends to all K segments
    assert all(sum(conc[b]) > sum(conc[a]) for a, b in ((1, 2), (2, 4), (4, 8)))
    assert sum(conc[8]) > 2 * sum(pair[8])


def test_cached_kv_lengths():
    h = head()
    f, _ = obs()
    seg_len = T + 1 + H
    for k in (1, 8):
        kv = h.memory_cache(f, None, context(k), PairwiseGrounding())
        assert {c.length for c in kv} == {T + seg_len}
        kv = h.memory_cache(f, None, context(k), ConcatGrounding(ConcatGrounding.Options(route="head")))
        assert {c.length for c in kv} == {T + k * seg_len}


def test_masked_padding_is_ignored_and_mask_changes_output():
    h = head(layers=4)
    f, s = obs()
    x = torch.randn(1, H, A)
    k = torch.tensor([0.3])
    g = ConcatGrounding(ConcatGrounding.Options(k=2, route="head"))
    ctx = context(2)
    ctx.chunk_mask[0, 1, 8:] = False  # segment 2 cut by its episode's end at step 8
    base = h(x, k, s, f, None, ctx, g)
    # what lies in the padded steps does not matter ...
    other = context(2)
    other.chunk_mask = ctx.chunk_mask.clone()
    other.features, other.states = ctx.features, ctx.states
    other.chunks = ctx.chunks.clone()
    other.chunks[0, 1, 8:] = 100.0
    assert torch.allclose(h(x, k, s, f, None, other, g), base, atol=1e-5)
    # ... but where the padding starts does
    moved = Context(ctx.features, ctx.states, ctx.chunks, ctx.chunk_mask.clone(), ctx.valid, ctx.distance)
    moved.chunk_mask[0, 1, 4:] = False
    assert not torch.allclose(h(x, k, s, f, None, moved, g), base, atol=1e-4)
    # a missing segment (valid False) is the same as not having it
    missing = Context(ctx.features, ctx.states, ctx.chunks, ctx.chunk_mask, torch.tensor([[True, False]]), ctx.distance)
    one = Context(
        ctx.features[:, :1], ctx.states[:, :1], ctx.chunks[:, :1], ctx.chunk_mask[:, :1], ctx.valid[:, :1], ctx.distance
    )
    assert torch.allclose(h(x, k, s, f, None, missing, g), h(x, k, s, f, None, one, g), atol=1e-5)


def test_observation_padding_mask_reaches_attention():
    h = head(layers=4)
    f, s = obs()
    x, k = torch.randn(1, H, A), torch.tensor([0.5])
    g = NoGrounding()
    f_pad = f.clone()
    f_pad[0, -2:] = 0.0  # zero rows are padding (ravla.backbones.base)
    a = h(x, k, s, f_pad, None, None, g)
    mask = torch.ones(1, T, dtype=torch.bool)
    b = h(x, k, s, f_pad, mask, None, g)  # the same rows declared real
    assert not torch.allclose(a, b, atol=1e-5)
    assert torch.allclose(a, h(x, k, s, f_pad[:, :-2], None, None, g), atol=1e-5)


def test_informed_prior_starts_from_the_retrieved_mean():
    h = head(layers=4)
    f, s = obs()
    ctx = context(3)
    ctx.valid[0, 2] = False  # a missing segment does not enter the mean
    traj = []
    out = h.sample(f, None, s, ctx, PairwiseGrounding(PairwiseGrounding.Options(k=3)), trajectory=traj)
    assert len(traj) == 5  # A^(0) and after each of the 4 Euler steps
    assert torch.allclose(traj[0], ctx.chunks[:, :2].mean(1))
    assert torch.equal(traj[-1], out)
    # the Gaussian prior does not
    traj_g = []
    h.sample(
        f,
        None,
        s,
        ctx,
        PairwiseGrounding(),
        PriorSpec(kind="gaussian"),
        trajectory=traj_g,
        generator=torch.Generator().manual_seed(0),
    )
    assert not torch.allclose(traj_g[0], ctx.chunks[:, :2].mean(1), atol=0.1)


def test_padded_steps_stay_out_of_the_mean():
    head(layers=4)  # seeds torch as in the other tests
    ctx = context(2)
    ctx.chunk_mask[0, 1, 10:] = False  # segment 2 ends at step 10: its padding must not count
    ctx.chunks[0, 1, 10:] = 100.0
    mean = retrieved_mean(ctx)
    assert torch.allclose(mean[0, :10], ctx.chunks[0, :, :10].mean(0))
    assert torch.equal(mean[0, 10:], ctx.chunks[0, 0, 10:])


def test_cached_sampling_equals_step_by_step_forward():
    h = head(layers=4)
    f, s = obs()
    ctx, g = context(2), PairwiseGrounding(PairwiseGrounding.Options(k=2))
    fast = h.sample(f, None, s, ctx, g)
    x = retrieved_mean(ctx)
    for i in range(4):
        x = x + 0.25 * h(x, torch.tensor([i * 0.25]), s, f, None, ctx, g)
    assert torch.allclose(fast, x, atol=1e-5)


def test_ricl_blend_and_its_training_target():
    g = RiclGrounding(RiclGrounding.Options(lambda_w=0.2, max_weight=0.9))
    ctx = context(1, b=3)
    ctx.distance = torch.tensor([0.0, 1.0, 5.0])
    w = g.interpolation(ctx.distance)
    assert torch.allclose(
        w, torch.tensor([0.9, float(torch.exp(torch.tensor(-0.2))), float(torch.exp(torch.tensor(-1.0)))])
    )
    pi = torch.randn(3, H, A)
    out = g.output(pi, ctx)
    assert torch.allclose(out, w[:, None, None] * ctx.chunks[:, 0] + (1 - w[:, None, None]) * pi)
    assert torch.allclose(g.target(out, ctx), pi, atol=1e-5)
    assert torch.equal(PairwiseGrounding().output(pi, ctx), pi)


def test_shapes_and_timestep_embedding():
    h = head(layers=4)
    f, s = obs(b=3)
    for g, ctx in ((NoGrounding(), None), (PairwiseGrounding(), context(1, b=3)), (ConcatGrounding(), context(4, b=3))):
        assert h.sample(f, None, s, ctx, g).shape == (3, H, A)
    e = timestep_embedding(torch.tensor([0.0, 0.5]), 32)
    assert e.shape == (2, 32) and not torch.allclose(e[0], e[1])


def test_head_has_alternating_blocks_as_gr00t():
    h = head()
    assert [b.cross for b in h.dit.blocks] == [True, False] * 8
