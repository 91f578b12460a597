"""Offline diagnosis (``ravla report diagnose``): leave-one-demonstration-out retrieval and the
head's error, on a small trained toy store."""

import numpy as np
import torch
import toy_world as tw

import ravla.stages.encode as encode
import ravla.stages.fit_policy as fit_policy
import ravla.stages.fit_retriever as fit_retriever
import ravla.stages.pretrain as pretrain
from ravla.data.normalize import compute_stats
from ravla.evaluate.diagnose import diagnose_policy, render, write_diagnosis
from ravla.policy.load import load_policy
from ravla.stages.context import StageContext
from ravla.store.memory import MemoryStore

torch.set_num_threads(1)
TRAIN, HELD = ["reach-left", "reach-right"], ["visit-two"]


def trained(context_seeds):
    store = MemoryStore(MemoryStore.Options())
    for t in TRAIN:
        for s in range(3):
            store.episodes.append(tw.demo(t, s))
    for s in context_seeds:
        store.episodes.append(tw.demo(HELD[0], s, split="context"))
    store.update_manifest(normalization=compute_stats(store.episodes, store.episodes.select(split="train")))
    spec = tw.make_spec(
        TRAIN,
        HELD,
        steps=(3, 3, 3),
        methods=[
            {"name": "vanilla", "grounding": {"kind": "none"}},
            {"name": "ra-vla", "grounding": {"kind": "pairwise", "k": 1}, "adherence": {}},
        ],
    )
    spec = spec.model_copy(update={"context": spec.context.model_copy(update={"demos_per_task": len(context_seeds)})})
    emb = tw.ToyEmbodiment()
    for name, mod in (
        ("pretrain", pretrain),
        ("encode", encode),
        ("fit-retriever", fit_retriever),
        ("fit-policy", fit_policy),
    ):
        mod.run(StageContext(spec, store, name, _embodiment=emb))
    return store


def test_a_twin_demonstration_is_retrieved_exactly_and_the_own_one_never():
    twins = trained([10_000, 10_000])  # two identical demonstrations: leave-one-out finds the other copy
    q = twins.read_buffer("context")
    d = diagnose_policy(load_policy(twins, "ra-vla"), twins, q, replan_every=8)["overall"]
    assert d["queries"] == int(q.mask[:, :8].any(axis=1).sum())
    assert d["retrieved"] == 0.0 and d["same_task"] == 1.0
    assert d["per_dim"]["retrieved"] == [0.0, 0.0, 0.0] and len(d["per_dim"]["policy"]) == 3
    assert abs(np.mean(d["per_dim"]["policy"]) - d["policy"]) < 1e-5  # dims average to the total
    assert d["gain"] == -d["policy"] and d["policy"] > 0  # a 3-step head does not copy exactly

    distinct = trained([10_000, 10_001])
    d2 = diagnose_policy(load_policy(distinct, "ra-vla"), distinct, distinct.read_buffer("context"), replan_every=8)[
        "overall"
    ]
    assert d2["retrieved"] > 0.0  # its own segment (error 0) is excluded from retrieval
    assert d2["mean_action"] > 0.0


def test_a_context_free_method_gets_only_its_own_error():
    store = trained([10_000, 10_001])
    out = {
        "replan_every": 8,
        "methods": {
            "vanilla": diagnose_policy(
                load_policy(store, "vanilla"), store, store.read_buffer("context"), replan_every=8
            )
        },
    }
    v = out["methods"]["vanilla"]["overall"]
    assert v["policy"] > 0 and "retrieved" not in v
    line = [r for r in render(out).splitlines() if r.startswith("| vanilla")][0]
    assert line.split("|")[4].strip() == "–"
    assert np.isfinite(v["mean_action"])


def test_train_queries_cover_the_trained_tasks_and_the_report_names_its_queries():
    store = trained([10_000, 10_001])
    vanilla = load_policy(store, "vanilla")
    train = diagnose_policy(vanilla, store, store.read_buffer("train"), replan_every=8)
    unseen = diagnose_policy(vanilla, store, store.read_buffer("context"), replan_every=8)
    assert set(train["tasks"]) == set(TRAIN) and set(unseen["tasks"]) == set(HELD)
    text = render({"queries": "train", "replan_every": 8, "methods": {"vanilla": train}})
    assert "Queries: the train buffer's demonstrations (the ones the policy was trained on)." in text
    for task in TRAIN:
        row = [r for r in text.splitlines() if r.startswith(f"| {task} |")][0]
        assert row.split("|")[3].strip() == f"{train['tasks'][task]['policy']:.4f}"
    assert "never trained on" in render({"replan_every": 8, "methods": {"vanilla": unseen}})
    for task, d in train["tasks"].items():  # the task's error, split by the phase its queries come from
        fifths = [x for x in d["by_fifth"]["policy"] if x is not None]
        assert len(d["by_fifth"]["policy"]) == 5 and len(fifths) >= 3
        assert min(fifths) <= d["policy"] <= max(fifths)
        row = [r for r in text.splitlines() if r.startswith(f"| {task} | vanilla |")][0]
        assert len(row.split("|")) == 5 + 4


def test_a_rewritten_diagnosis_leaves_a_hard_linked_copy_of_the_store_alone(tmp_path):
    store = trained([10_000, 10_001])
    vanilla = load_policy(store, "vanilla")
    runs = [
        {
            "queries": "context",
            "replan_every": 8,
            "methods": {"vanilla": diagnose_policy(vanilla, store, buf, replan_every=8)},
        }
        for buf in (store.read_buffer("context"), store.read_buffer("train"))
    ]
    original, copy = tmp_path / "store" / "report", tmp_path / "copy" / "report"
    write_diagnosis(original, "diagnosis", runs[0])
    copy.mkdir(parents=True)
    for f in original.iterdir():  # the copy as `cp -al store copy` makes it: the same inodes
        (copy / f.name).hardlink_to(f)
    kept = {f.name: f.read_bytes() for f in copy.iterdir()}
    write_diagnosis(original, "diagnosis", runs[1])  # another diagnosis written into the original
    assert (original / "diagnosis.md").read_text() == render(runs[1]) != kept["diagnosis.md"].decode()
    assert {f.name: f.read_bytes() for f in copy.iterdir()} == kept
    assert sorted(f.name for f in original.iterdir()) == ["diagnosis.json", "diagnosis.md"]  # no temporary left


def test_an_unknown_query_buffer_is_one_error_naming_the_store_s_buffers(monkeypatch):
    import pytest

    import ravla.store
    from ravla.errors import RavlaError
    from ravla.evaluate.diagnose import diagnose_store

    store = trained([10_000, 10_001])
    monkeypatch.setattr(ravla.store, "open_store", lambda path: store)
    with pytest.raises(RavlaError, match=r"no 'held' buffer \(buffers: .*context.*train"):
        diagnose_store("stores/x", queries="held", replan_every=8)
