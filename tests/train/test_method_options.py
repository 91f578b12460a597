"""What the paper defines per method, on the toy world's stages: the informed prior and who gets it,
re-fitting only the method that changed, RAEA/RICL conditioning through the backbone, replay, and
the fit-policy options (curves, every-frame samples)."""

import numpy as np
import pytest
import torch
import toy_world as tw

import ravla.stages.encode as encode
import ravla.stages.fit_policy as fit_policy
import ravla.stages.fit_retriever as fit_retriever
import ravla.stages.pretrain as pretrain
from ravla.policy import checkpoint
from ravla.policy.load import load_policy
from ravla.runner import STAGES, StageContext
from ravla.spec import PriorSpec

torch.set_num_threads(1)
TRAIN, HELD = ["reach-left", "reach-right", "pick-center"], ["visit-two"]
METHODS = [
    {"name": "vanilla", "grounding": {"kind": "none"}},
    {"name": "ra-vla", "grounding": {"kind": "pairwise", "k": 1}, "adherence": {"weight": 0.1, "margin": 0.01}},
    {"name": "raea", "grounding": {"kind": "concat", "k": 2}},
    {"name": "ricl-r", "grounding": {"kind": "ricl", "lambda_w": 0.2}},
    {"name": "replay", "grounding": {"kind": "replay"}},
]


def stages(spec, store, emb, names=("pretrain", "encode", "fit-retriever", "fit-policy")):
    mods = {"pretrain": pretrain, "encode": encode, "fit-retriever": fit_retriever, "fit-policy": fit_policy}
    return {n: mods[n].run(StageContext(spec, store, n, _embodiment=emb)) for n in names}


@pytest.fixture(scope="module")
def run():
    store = tw.make_store(TRAIN, HELD, demos=3, context_demos=2)
    spec = tw.make_spec(TRAIN, HELD, steps=(3, 3, 6), methods=METHODS)
    emb = tw.ToyEmbodiment()
    return store, spec, emb, stages(spec, store, emb)


def observation(store, i=0):
    ep = store.episodes.get(store.episodes.select(split="context")[0])
    return {
        "images": {c: ep.image(c)[i] for c in ep.cameras},
        "state": ep.data["state"][i],
        "instruction": ep.meta.instruction,
    }


def inputs(policy, store, rows):
    """Backbone input tokens, normalised state and a context of buffer rows, for one observation."""
    obs = observation(store)
    images = {c: torch.as_tensor(v)[None] for c, v in obs["images"].items()}
    tok = policy.backbone.tokens(images, [obs["instruction"]])
    state = policy.norm_s(torch.as_tensor(obs["state"])[None])
    z = policy.retriever.embed(tok, images if policy.retriever.needs_images else None)
    return tok, state, policy.table.gather(np.asarray([rows]), z)


# -- the prior ----------------------------------------------------------------------------------


def test_defaults_give_the_informed_prior_to_ra_vla_only(run):
    spec = run[1]
    kinds = {m.name: m.prior.kind for m in spec.methods}
    assert kinds == {
        "vanilla": "gaussian",
        "ra-vla": "retrieved-mean",
        "raea": "gaussian",
        "ricl-r": "gaussian",
        "replay": "gaussian",
    }
    assert all(m.prior.noise == 0.0 for m in spec.methods)


@torch.no_grad()
def test_a_head_trained_with_noise_0_starts_sampling_exactly_at_the_retrieved_mean(run):
    store = run[0]
    p = load_policy(store, "ra-vla")
    assert p.prior == PriorSpec(kind="retrieved-mean", noise=0.0)
    tok, state, ctx = inputs(p, store, [3])
    h, m = p.condition(tok, ctx)
    traj = []
    p.head.sample(h, m, state, ctx, p.grounding, p.prior, trajectory=traj, generator=torch.Generator().manual_seed(5))
    assert torch.equal(traj[0], ctx.chunks[:, 0])  # K = 1: the mean is the one segment's chunk, bit for bit
    # in training too: noise 0 adds nothing, noise 0.1 does
    a0 = p.head.initial(1, ctx, p.grounding, p.prior, train=True, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a0, ctx.chunks[:, 0])
    noisy = p.head.initial(
        1,
        ctx,
        p.grounding,
        PriorSpec(kind="retrieved-mean", noise=0.1),
        train=True,
        generator=torch.Generator().manual_seed(5),
    )
    assert not torch.equal(noisy, ctx.chunks[:, 0]) and (noisy - ctx.chunks[:, 0]).abs().max() < 1.0


@torch.no_grad()
def test_baselines_start_from_a_standard_normal(run):
    store = run[0]
    for name in ("raea", "ricl-r"):
        p = load_policy(store, name)
        assert p.prior.kind == "gaussian"
        tok, state, ctx = inputs(p, store, [3, 4] if name == "raea" else [3])
        a0 = p.head.initial(1, ctx, p.grounding, p.prior, train=False, generator=torch.Generator().manual_seed(7))
        assert torch.equal(a0, torch.randn(a0.shape, generator=torch.Generator().manual_seed(7)))
        assert not torch.allclose(a0, ctx.chunks[:, 0], atol=0.1)


# -- RAEA and RICL through the backbone --------------------------------------------------------


@torch.no_grad()
def test_raea_and_ricl_backbones_see_the_retrieved_segments_pairwise_does_not(run):
    store = run[0]
    for name, rows_a, rows_b in (("raea", [3, 4], [15, 20]), ("ricl-r", [3], [20])):
        p = load_policy(store, name)
        assert p.grounding.conditions_backbone and p.prompt is not None
        tok, _, ctx_a = inputs(p, store, rows_a)
        _, _, ctx_b = inputs(p, store, rows_b)
        h_a, m_a = p.condition(tok, ctx_a)
        h_b, _ = p.condition(tok, ctx_b)
        n, k = tok.tokens.shape[1], len(rows_a)
        assert h_a.shape[1] == n + k * (n + 1 + 16) and m_a.shape == h_a.shape[:2]  # query + K segments
        assert not torch.allclose(h_a, h_b, atol=1e-4)
        assert not torch.allclose(h_a[:, :n], h_b[:, :n], atol=1e-4)  # the query's own features change too
    p = load_policy(store, "ra-vla")
    assert not p.grounding.conditions_backbone
    tok, state, ctx_a = inputs(p, store, [3])
    _, _, ctx_b = inputs(p, store, [20])
    (h_a, m_a), (h_b, _) = p.condition(tok, ctx_a), p.condition(tok, ctx_b)
    assert torch.equal(h_a, h_b) and h_a.shape[1] == tok.tokens.shape[1]
    # ... yet its head does see the segments
    g = torch.Generator
    out_a = p.head.sample(h_a, m_a, state, ctx_a, p.grounding, p.prior, generator=g().manual_seed(0))
    out_b = p.head.sample(h_a, m_a, state, ctx_b, p.grounding, p.prior, generator=g().manual_seed(0))
    assert not torch.allclose(out_a, out_b, atol=1e-4)


def test_a_demonstration_added_at_run_time_brings_its_tokens(run):
    store = run[0]
    p = load_policy(store, "raea")
    n = len(p.table)
    ep = store.episodes.get(store.episodes.select(split="context")[1])
    added = p.add_episode(ep)
    assert p.table.tokens.shape[0] == len(p.table) == n + added["segments_added"]
    out = p.infer(observation(store), context=added["rows"][:2])  # the new rows prompt the backbone
    assert out["actions"].shape == (16, 3) and np.isfinite(out["actions"]).all()


def test_fit_policy_trains_the_prompt_encoder_of_backbone_conditioned_schemes(run):
    store = run[0]
    init = fit_policy.PromptEncoder
    ckpt = checkpoint.load(store.stage_dir("fit-policy") / "raea.safetensors")
    assert ckpt["prompt"] is not None and ckpt["summary"]["steps"] == 6
    fresh = init(ckpt["prompt"]["token_dim"], 3, 3, 16).state_dict()
    assert set(fresh) == set(ckpt["prompt"]["state"])
    assert checkpoint.load(store.stage_dir("fit-policy") / "ra-vla.safetensors")["prompt"] is None


# -- RICL's distance scale, fitted in fit-policy ---------------------------------------------------


def test_ricl_distance_scale_is_the_median_training_nearest_neighbour_distance(run):
    store, spec = run[0], run[1]
    buf = store.read_buffer("train")
    ids, _ = fit_policy.retrieve_excluding_own(spec.index, buf.keys, buf.episode, 1)
    d = np.linalg.norm(buf.keys - buf.keys[ids[:, 0]], axis=1)
    p = load_policy(store, "ricl-r")
    assert p.grounding.scale == pytest.approx(float(np.median(d)), rel=1e-4)
    assert p.grounding.scale < 1.0  # unit-norm keys: raw distances are small
    w = run[3]["fit-policy"]["ricl-r"]["interpolation"]  # the training samples' weights, in the manifest
    assert w["n"] == len(d) and 0.5 < w["median"] < 0.95 and w["cap"] == 0.95


# -- replay ---------------------------------------------------------------------------------------


def test_replay_executes_the_retrieved_chunk_as_is(run):
    store = run[0]
    p = load_policy(store, "replay")
    buf = store.read_buffer("context")
    for row in (0, 7):
        out = p.infer(observation(store), context=[row])
        assert np.allclose(out["actions"], buf.chunks[row], atol=1e-5)
    out = p.infer(observation(store))  # retrieval picks the row, the chunk is that row's
    assert np.allclose(out["actions"], buf.chunks[out["segment_ids"][0]], atol=1e-5)
    assert run[3]["fit-policy"]["replay"]["reused"] == "pretrain"


# -- the fit-policy manifest's curves ---------------------------------------------------------------


def test_fit_policy_summary_has_loss_and_adherence_curves(run):
    out = run[3]["fit-policy"]
    c = out["ra-vla"]["curve"]
    assert [p["step"] for p in c] == [6]  # log_every 10 > 6 steps: one point
    assert {"loss", "rel", "irrel", "adhere", "hinge"} <= set(c[0]) and 0.0 <= c[0]["hinge"] <= 1.0
    assert 0.0 <= out["ra-vla"]["hinge_share"] <= 1.0
    assert "hinge" not in out["raea"]["curve"][0]  # no adherence loss: no hinge


# -- re-fitting only what changed (keep last: it re-fits ra-vla in the shared store) ----------------


def test_changing_one_methods_prior_refits_only_that_method(run):
    store, spec, emb, _ = run
    changed = [dict(m) for m in METHODS]
    changed[1] = {**changed[1], "prior": {"kind": "retrieved-mean", "noise": 0.1}}
    changed[3] = {**changed[3], "velocity_scale": 0.5}  # a sampling option: no re-fit either
    spec2 = tw.make_spec(TRAIN, HELD, steps=(3, 3, 6), methods=changed)
    # pretrain's inputs do not include the methods: it is not re-run
    pre = next(s for s in STAGES if s.name == "pretrain")
    assert spec.section_hash(*pre.sections) == spec2.section_hash(*pre.sections)
    out = stages(spec2, store, emb, ("fit-retriever", "fit-policy"))
    assert all(r.get("reused") for r in out["fit-retriever"].values())  # no retriever re-trained
    fp = out["fit-policy"]
    assert fp["ricl-r"]["kept"] == "ricl-r" and fp["raea"]["kept"] == "raea" and fp["vanilla"]["kept"] == "vanilla"
    assert "kept" not in fp["ra-vla"] and fp["ra-vla"]["steps"] == 6
    assert load_policy(store, "ricl-r").velocity_scale == 0.5  # the kept checkpoint carries the new option
    assert load_policy(store, "ra-vla").prior.noise == 0.1
    # forced, nothing is kept
    forced = fit_policy.run(StageContext(spec2, store, "fit-policy", _embodiment=emb, force=True))
    assert not any("kept" in m for m in forced.values())


def test_every_frame_samples():
    store = tw.make_store(TRAIN[:2], HELD, demos=2, context_demos=2)
    spec = tw.make_spec(TRAIN[:2], HELD, steps=(2, 2, 2), methods=[METHODS[1], METHODS[3]])
    spec = spec.model_copy(update={"fit_policy": spec.fit_policy.model_copy(update={"samples": "every-frame"})})
    out = stages(spec, store, tw.ToyEmbodiment())
    frames = int(store.episodes.episode_lengths()[store.episodes.select(split="train")].sum())
    assert out["fit-policy"]["ra-vla"]["samples"] == frames
    assert out["fit-policy"]["ricl-r"]["samples"] == frames
    assert out["encode"]["train"]["segments"] < frames / 3  # segment starts: every 4th frame
