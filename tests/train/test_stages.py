"""The training stages' contracts, on small structured demonstrations (fast, no simulator): what they
write, own-demonstration exclusion, DTW pairs, and the held-out leak check."""

import numpy as np
import pytest
import torch
import toy_world as tw

import ravla.stages.encode as encode
import ravla.stages.fit_policy as fit_policy
import ravla.stages.fit_retriever as fit_retriever
import ravla.stages.pretrain as pretrain
from ravla.errors import RavlaError
from ravla.registry import registry
from ravla.stages.context import StageContext
from ravla.store.base import BufferData
from ravla.store.cache import load_split

torch.set_num_threads(1)
TRAIN, HELD = ["reach-left", "reach-right", "pick-center"], ["visit-two"]


@pytest.fixture(scope="module")
def run():
    store = tw.make_store(TRAIN, HELD, demos=3, context_demos=2)
    spec = tw.make_spec(
        TRAIN,
        HELD,
        steps=(3, 3, 3),
        methods=[
            {"name": "vanilla", "grounding": {"kind": "none"}},
            {"name": "ra-vla", "grounding": {"kind": "pairwise", "k": 2}, "adherence": {}},
            {"name": "raea-visual", "grounding": {"kind": "concat", "k": 2}, "retriever": {"kind": "visual"}},
        ],
    )
    emb = tw.ToyEmbodiment()
    out = {}
    for name, mod in (
        ("pretrain", pretrain),
        ("encode", encode),
        ("fit-retriever", fit_retriever),
        ("fit-policy", fit_policy),
    ):
        out[name] = mod.run(StageContext(spec, store, name, _embodiment=emb))
    return store, spec, emb, out


def test_stage_outputs(run):
    store, spec, _, out = run
    assert (store.stage_dir("pretrain") / "backbone.safetensors").is_file()
    assert (store.stage_dir("pretrain") / "head.safetensors").is_file()
    n_train = out["encode"]["train"]["segments"]
    assert n_train == sum(len(range(0, n, 4)) for n in store.episodes.episode_lengths()[:9])
    rid = [k for k in out["fit-retriever"] if k != "default"][0]
    assert rid.startswith("visual-")
    assert set(store.buffers()) == {"train", "context", f"train@{rid}", f"context@{rid}"}
    buf = store.read_buffer("train")
    assert buf.keys.shape == (n_train, 64) and np.allclose(np.linalg.norm(buf.keys, axis=1), 1, atol=1e-5)
    assert buf.features.shape[0] == n_train and buf.chunks.shape[1:] == (16, 3)
    assert set(buf.task) == set(TRAIN)
    assert set(store.read_buffer("context").task) == set(HELD)
    assert store.read_buffer(f"train@{rid}").keys.shape[1] == 32  # visual: pooled token width
    for m in ("vanilla", "ra-vla", "raea-visual"):
        assert (store.stage_dir("fit-policy") / f"{m}.safetensors").is_file()
    assert out["fit-policy"]["raea-visual"]["retriever"] == rid


def test_features_are_cached_not_recomputed(run):
    store = run[0]
    split = load_split(store.stage_dir("encode") / "train")
    backbone, _ = encode.load_backbone(store)
    from ravla.store.segments import read_images, segments_of

    seg = segments_of(store.episodes, store.episodes.select(split="train"), 16, 4)
    ids = np.arange(3)
    imgs = {c: torch.from_numpy(a) for c, a in read_images(store.episodes, seg, ids).items()}
    with torch.no_grad():
        _, h, _ = backbone(imgs, [seg.instruction[i] for i in ids])
    assert np.allclose(split["features"][:3], h.numpy(), atol=1e-5)
    assert np.array_equal(store.read_buffer("train").features, np.asarray(split["features"]))


def test_context_excludes_the_samples_own_demonstration():
    rng = np.random.default_rng(0)
    keys = rng.standard_normal((60, 8)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    episode = np.repeat(np.arange(6), 10)
    spec = registry().options("indexes", {"kind": "exact"}, where="index")
    ids, scores = fit_policy.retrieve_excluding_own(spec, keys, episode, 3)
    assert (ids >= 0).all()
    assert not (episode[ids] == episode[:, None]).any()
    # and they are the best of the others
    sims = keys @ keys.T
    sims[episode[:, None] == episode[None]] = -np.inf
    assert np.array_equal(ids, np.argsort(-sims, axis=1)[:, :3])
    rand = fit_policy.random_other(episode, episode, 4, rng)
    assert not (episode[rand] == episode[:, None]).any()


def test_dtw_pairs_stay_within_a_task(run):
    store = run[0]
    split = load_split(store.stage_dir("encode") / "train")
    pairs = fit_retriever.dtw_pairs(store.episodes, split, np.random.default_rng(0))
    assert len(pairs) > 0
    assert (split["task"][pairs[:, 0]] == split["task"][pairs[:, 1]]).all()
    assert (split["episode"][pairs[:, 0]] != split["episode"][pairs[:, 1]]).all()


def test_a_held_out_task_in_the_training_buffer_is_refused(run):
    store, spec, emb, _ = run
    buf = store.read_buffer("train")
    leaked = BufferData(**{n: getattr(buf, n) for n in BufferData.ARRAYS}, attrs=buf.attrs)
    leaked.task = leaked.task.copy()
    leaked.task[0] = "visit-two"
    original = buf
    store.write_buffer("train", leaked)
    try:
        with pytest.raises(RavlaError, match="held-out task"):
            fit_policy.run(StageContext(spec, store, "fit-policy", _embodiment=emb))
    finally:
        store.write_buffer("train", original)


def test_policy_runs_with_k2_pairwise(run):
    from ravla.policy.load import load_policy

    store = run[0]
    p = load_policy(store, "ra-vla")
    ep = store.episodes.get(store.episodes.select(split="context")[0])
    out = p.infer(
        {
            "images": {c: ep.image(c)[0] for c in ep.cameras},
            "state": ep.data["state"][0],
            "instruction": ep.meta.instruction,
        }
    )
    assert out["actions"].shape == (16, 3) and out["segment_ids"].shape == (2,)
    assert out["scores"][0] >= out["scores"][1]


def test_encode_buffers_only_the_first_n_context_demonstrations():
    """A store holding more context demos than ``context.demos_per_task`` (collected for a larger N
    earlier) buffers only the first N of each held-out task."""
    store = tw.make_store(TRAIN[:1], HELD, demos=2, context_demos=3)
    spec = tw.make_spec(TRAIN[:1], HELD, steps=(2, 2, 2))
    spec = spec.model_copy(update={"context": spec.context.model_copy(update={"demos_per_task": 2})})
    emb = tw.ToyEmbodiment()
    pretrain.run(StageContext(spec, store, "pretrain", _embodiment=emb))
    out = encode.run(StageContext(spec, store, "encode", _embodiment=emb))
    ctx_eps = store.episodes.select(split="context", tasks=HELD)
    assert len(ctx_eps) == 3
    split = load_split(store.stage_dir("encode") / "context")
    assert set(np.unique(split["episode"]).tolist()) == set(ctx_eps[:2])
    assert out["context"]["episodes"] == 2


def test_a_method_with_its_own_retriever_loads_the_buffer_that_retriever_keyed(run):
    from ravla.policy.load import load_policy

    store = run[0]
    rid = [k for k in run[3]["fit-retriever"] if k != "default"][0]
    visual = load_policy(store, "raea-visual")  # buffer="context": the split, keyed by its own retriever
    assert visual.metadata()["buffer"] == f"context@{rid}"
    assert visual.table.keys.shape[1] == 32 and len(visual.rows) == len(store.read_buffer("context"))
    assert load_policy(store, "ra-vla").metadata()["buffer"] == "context"
    with pytest.raises(RavlaError, match="keyed by retriever"):
        load_policy(store, "ra-vla", buffer=f"context@{rid}")  # an explicit name is taken as is, and checked


def test_load_policy_puts_every_parameter_on_the_device_asked_for(run, monkeypatch):
    from ravla.policy.load import load_policy

    store = run[0]
    ep = store.episodes.get(store.episodes.select(split="context")[0])
    obs = {
        "images": {c: ep.image(c)[0] for c in ep.cameras},
        "state": ep.data["state"][0],
        "instruction": ep.meta.instruction,
    }
    default = load_policy(store, "ra-vla").infer(obs)["actions"]
    p = load_policy(store, "ra-vla", device="cpu")
    modules = [p.backbone, p.retriever, p.head] + ([p.prompt] if p.prompt is not None else [])
    assert all(t.device == torch.device("cpu") for m in modules for t in [*m.parameters(), *m.buffers()])
    np.testing.assert_array_equal(p.infer(obs)["actions"], default)  # CPU fp32: the same numbers
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(RavlaError, match=r"^device: cuda:1 requested, 0 CUDA device\(s\) present$"):
        load_policy(store, "ra-vla", device="cuda:1")
    bf16 = load_policy(store, "ra-vla", device="cpu", precision="bf16").infer(obs)["actions"]
    assert np.isfinite(bf16).all() and bf16.shape == default.shape


def test_a_smaller_buffer_keeps_the_first_demonstrations_of_each_task(run):
    """evaluate.context_demos / load_policy(demos_per_task=n): table 4's N without re-fitting."""
    from ravla.policy.load import first_demos, load_policy

    store = run[0]
    full = load_policy(store, "ra-vla")
    one = load_policy(store, "ra-vla", demos_per_task=1)
    per_task_full = {t: set(full.table.episode[full.table.task == t].tolist()) for t in set(full.table.task)}
    assert all(len(e) == 2 for e in per_task_full.values())  # the fixture buffers 2 per task
    kept = {t: set(one.table.episode[one.table.task == t].tolist()) for t in set(one.table.task)}
    assert kept == {t: {min(e)} for t, e in per_task_full.items()}
    assert len(one.table) == sum((full.table.episode == min(e)).sum() for e in per_task_full.values())
    # it still retrieves: only from what it kept
    ep = store.episodes.get(store.episodes.select(split="context")[-1])
    out = one.infer(
        {"images": {c: ep.image(c)[0] for c in ep.cameras}, "state": ep.data["state"][0], "instruction": "x"}
    )
    assert set(out["segment_episodes"].tolist()) <= set().union(*kept.values())
    rows = first_demos(np.array([5, 5, 3, 9, 3, 7]), np.array(["a", "a", "a", "b", "a", "b"]), 1)
    assert rows.tolist() == [2, 4, 5]
