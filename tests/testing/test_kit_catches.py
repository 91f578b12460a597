"""The conformance kit fails a plugin that gets its group's contract wrong, saying what is wrong; each
broken plugin here is a working built-in with one mistake."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ravla.data.scripted import ScriptedSource
from ravla.grounding.ricl import RiclGrounding
from ravla.index.exact import ExactIndex
from ravla.registry import registry
from ravla.retrievers.visual import VisualRetriever
from ravla.store.memory import MemoryEpisodes, MemoryStore
from ravla.testing import (
    ToyEmbodiment,
    as_kind,
    check_embodiment,
    check_grounding,
    check_index,
    check_retriever,
    check_source,
    check_store,
    tiny_compose,
    tiny_spec,
)
from ravla.testing.toy import ToyEnv

torch.set_num_threads(1)


class Unnormalised(VisualRetriever):
    def embed(self, tokens, images=None):
        return super().embed(tokens) * 3.0


class SeesPadding(VisualRetriever):
    def embed(self, tokens, images=None):
        return F.normalize(tokens.tokens.mean(1), dim=-1)


class Ascending(ExactIndex):
    def search(self, queries, k):
        s, i = super().search(queries, k)
        return s[:, ::-1].copy(), i[:, ::-1].copy()


class WrongTarget(RiclGrounding):
    def target(self, actions, ctx):
        return actions  # the rearranged target forgotten: π learns A, and the blend executes something else


class LeakyExtend(MemoryEpisodes):
    def extend(self, episodes):
        return [self.append(ep) for ep in episodes]  # no rollback: half a transaction stays


class LeakyStore(MemoryStore):
    def __init__(self, options=None, **context):
        super().__init__(options, **context)
        self.episodes = LeakyExtend()


class ShortState(ToyEnv):
    def _obs(self):
        obs = super()._obs()
        return {**obs, "state": obs["state"][:2]}


class ShortStateToy(ToyEmbodiment):
    def make_env(self, task, seed, *, render=True):
        return ShortState(self.tasks()[task], seed, render)


class Miscounting(ScriptedSource):
    def stats(self):
        return {t: {"kept": 0, "discarded": 0} for t in super().stats()}


@pytest.mark.parametrize(
    ("check", "plugin", "why"),
    [
        (check_retriever, Unnormalised, "must return unit-norm keys"),
        (check_retriever, SeesPadding, "must ignore padding"),
        (check_index, Ascending, "a key's own row is not its top hit"),
        (check_grounding, WrongTarget, r"output\(target\(A, ctx\), ctx\) must give A back"),
        (check_store, LeakyStore, "a failed extend must add nothing"),
        (check_embodiment, ShortStateToy, r"state must be finite \(3,\), got \(2,\)"),
        (check_source, Miscounting, "counts 0 kept episodes, it yielded 2"),
    ],
)
def test_a_broken_plugin_fails_its_check_with_the_reason(check, plugin, why):
    with pytest.raises(AssertionError, match=why) as exc:
        check(plugin, compose=False) if check not in (check_store, check_embodiment) else check(plugin)
    assert plugin.__name__ in str(exc.value)


def test_a_plugin_that_does_not_fit_its_group_fails_before_it_is_built():
    class Stray:
        class Options(VisualRetriever.Options):
            pass

    with pytest.raises(AssertionError, match="retriever .*Stray does not subclass ravla.retrievers.base.Retriever"):
        check_retriever(Stray)


class TrainsBadly(VisualRetriever):
    """Passes the unit checks; breaks once fit-retriever trains it (its batches are larger)."""

    trainable = True

    def __init__(self, options=None, **context):
        super().__init__(options, **context)
        self.scale = torch.nn.Parameter(torch.ones(()))

    def embed(self, tokens, images=None):
        if self.training and len(tokens) > 8:
            raise RuntimeError("batch too large")
        return F.normalize(super().embed(tokens) * self.scale, dim=-1)


def test_the_tiny_compose_names_the_stage_that_failed_and_forgets_the_kind():
    with as_kind("retrievers", TrainsBadly) as kind:
        assert kind in registry().kinds("retrievers")
        with pytest.raises(
            AssertionError,
            match=r"TrainsBadly: the tiny compose failed in stage fit-retriever: "
            r"RuntimeError: batch too large",
        ):
            tiny_compose(tiny_spec(retriever={"kind": kind}), what="TrainsBadly")
    assert kind not in registry().kinds("retrievers")


def test_an_uninstalled_class_passes_through_a_real_compose():
    class Scaled(VisualRetriever):  # a correct retriever no entry point declares
        pass

    check_retriever(Scaled)
    assert not any(i.plugin is Scaled for i in registry().info("retrievers"))
    run = None
    with as_kind("retrievers", Scaled) as kind:
        run = tiny_compose(tiny_spec(retriever={"kind": kind}))
    assert set(run.summaries) == {"collect", "pretrain", "encode", "fit-retriever", "fit-policy", "evaluate"}
    assert run.summaries["fit-retriever"]["default"]["kind"] == kind
    assert np.allclose(np.linalg.norm(run.store.read_buffer("context").keys, axis=1), 1, atol=1e-5)
