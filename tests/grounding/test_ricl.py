"""RICL's interpolation on a buffer with known distances: RICL_G's weight below 0.5, RICL_R's above,
the cap rarely binding, and the blend and its rearranged training target agreeing."""

import numpy as np
import torch

from ravla.grounding.ricl import RiclGrounding
from ravla.policy.context import ContextTable
from ravla.store.base import BufferData

H, A = 16, 2


def buffer_and_queries(n: int = 200, seed: int = 0):
    """Unit-norm keys in 2-D; query i sits at a known angle θ_i from its nearest key, so d_i = 2 sin(θ_i / 2)
    (≈ 0.02–0.08, the raw scale of the retriever's nearest-neighbour distances)."""
    rng = np.random.default_rng(seed)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)  # keys 2π/n ≈ 0.03 rad apart
    keys = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], 1).astype(np.float32)
    theta = rng.uniform(0.02, 0.08, n)  # off-plane tilt: the nearest key stays key i
    q = np.stack([np.cos(phi) * np.cos(theta), np.sin(phi) * np.cos(theta), np.sin(theta)], 1).astype(np.float32)
    data = BufferData(
        keys=keys,
        features=np.ones((n, 4, 8), np.float32),
        states=np.zeros((n, 3), np.float32),
        chunks=rng.normal(size=(n, H, A)).astype(np.float32),
        mask=np.ones((n, H), bool),
        episode=np.arange(n),
        t=np.zeros(n, np.int64),
        task=np.array(["t"] * n, dtype=object),
    )
    table = ContextTable(data, lambda x: x, lambda x: x)
    ctx = table.gather(np.arange(n)[:, None], torch.from_numpy(q))
    return ctx, 2 * np.sin(theta / 2)


def weights(lambda_w: float, ctx, **options) -> torch.Tensor:
    g = RiclGrounding(RiclGrounding.Options(lambda_w=lambda_w, **options))
    g.fit(ctx.distance)  # fit-policy: the training samples' nearest-neighbour distances
    return g, g.interpolation(ctx.distance)


def test_the_distances_are_the_known_ones():
    ctx, d = buffer_and_queries()
    assert np.allclose(ctx.distance.numpy(), d, atol=1e-5)


def test_ricl_g_weighs_the_policy_ricl_r_the_expert():
    ctx, _ = buffer_and_queries()
    g_g, w_g = weights(1.0, ctx)
    g_r, w_r = weights(0.2, ctx)
    # w_G < 0.5 where d > ln 2 · median: three quarters of this uniform spread
    assert (w_g < 0.5).float().mean() > 0.7  # RICL_G "prioritizes the VLA's generative output"
    assert (w_r > 0.5).float().mean() > 0.95  # RICL_R "assigns higher weight to the retrieved expert action"
    assert float(w_g.median()) < 0.5 < float(w_r.median())
    for g, w in ((g_g, w_g), (g_r, w_r)):
        assert (w >= g.options.max_weight - 1e-6).float().mean() <= 0.05  # the cap binds for ≤ 5 % of queries
    # on the raw scale of unit-norm keys both would sit near 1, at the cap: the two variants collapse
    _, raw_g = weights(1.0, ctx, distance_scale="none")
    _, raw_r = weights(0.2, ctx, distance_scale="none")
    assert (raw_g > 0.9).all() and (raw_r > 0.9).all()


def test_the_scale_is_saved_and_restored():
    ctx, d = buffer_and_queries()
    g, w = weights(0.2, ctx)
    assert g.scale == np.float32(np.median(d)) or abs(g.scale - np.median(d)) < 1e-6
    g2 = RiclGrounding(RiclGrounding.Options(lambda_w=0.2))
    g2.load_state(g.state())
    assert torch.equal(g2.interpolation(ctx.distance), w)


def test_blend_and_its_inverse_target_agree():
    ctx, _ = buffer_and_queries(n=50)
    for lw in (1.0, 0.2):
        g, w = weights(lw, ctx)
        actions = torch.randn(50, H, A)
        target = g.target(actions, ctx)  # what π is trained to produce
        assert torch.allclose(g.output(target, ctx), actions, atol=1e-4)  # … blends back into the demonstration
        pi = torch.randn(50, H, A)
        assert torch.allclose(g.target(g.output(pi, ctx), ctx), pi, atol=1e-4)
        wb = w[:, None, None]
        assert torch.allclose(g.output(pi, ctx), wb * ctx.chunks[:, 0] + (1 - wb) * pi, atol=1e-6)
