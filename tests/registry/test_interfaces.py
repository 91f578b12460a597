"""The registry checks every kind against its group's base class or protocol when it loads."""

from __future__ import annotations

import pytest
import torch

from ravla.errors import RavlaError
from ravla.registry import GROUPS, Options, PluginSpec, Registry, registry
from ravla.retrievers.base import Retriever


class NotARetriever:  # what docs/plugins.md's example used to be: embeds, but is no nn.Module
    class Options(Options):
        dim: int = 8

    def __init__(self, options, **_):
        self.dim = options.dim

    def embed(self, tokens, images=None):
        return torch.zeros(len(tokens), self.dim)


class HalfRetriever(Retriever):  # subclasses the base but forgets its abstract method
    class Options(Options):
        pass


class NoOptions(Retriever):
    def embed(self, tokens, images=None):
        return tokens.tokens.mean(1)


class HalfSource:
    class Options(Options):
        pass

    def episodes(self, tasks, *, split, per_task, seed_base):
        return iter(())


@pytest.mark.parametrize(
    ("group", "plugin", "why"),
    [
        ("retrievers", NotARetriever, "does not subclass ravla.retrievers.base.Retriever"),
        ("retrievers", HalfRetriever, "lacks method embed of ravla.retrievers.base.Retriever"),
        ("retrievers", NoOptions, "has no 'Options' model"),
        ("sources", HalfSource, "lacks method stats of ravla.data.source.Source"),
    ],
)
def test_a_kind_that_does_not_fit_is_refused_by_name(group, plugin, why):
    reg = Registry()
    info = reg.add(group, "stray", plugin, distribution="ravla-contrib-demo")
    assert info.plugin is None and info.mismatch and why in info.error
    with pytest.raises(RavlaError) as exc:
        reg.options(group, {"kind": "stray"}, where="retriever")
    msg = str(exc.value)
    singular = {"retrievers": "retriever", "sources": "source"}[group]
    assert f"{singular} 'stray' (ravla-contrib-demo) {why}" in msg and "\n" not in msg
    # the rest of the group still loads
    assert all(i.plugin is not None for i in reg.info(group) if i.kind != "stray")


def test_every_group_has_an_interface_that_imports():
    from ravla.interfaces import INTERFACES

    assert set(INTERFACES) == set(GROUPS)
    for group, interface in INTERFACES.items():
        assert isinstance(interface.load(), type), group


def test_every_installed_kind_fits_its_group():
    for group in GROUPS:
        for info in registry().info(group):
            assert info.error is None, f"{group}/{info.kind} ({info.distribution}): {info.error}"


def test_a_factory_is_checked_on_what_it_builds():
    def factory(options, **_):
        return NotARetriever(NotARetriever.Options())

    factory.Options = NotARetriever.Options
    reg = Registry()
    reg.add("retrievers", "made", factory, distribution="ravla-contrib-demo")
    with pytest.raises(
        RavlaError,
        match=r"retriever 'made' \(ravla-contrib-demo\) built a NotARetriever, not a "
        r"ravla.retrievers.base.Retriever",
    ):
        reg.build("retrievers", PluginSpec("made", NotARetriever.Options()))
