"""What each plugin group requires of a kind, checked by the registry when the kind loads.

A group's interface is a base class (an ABC that the stages rely on for more than its methods:
``nn.Module``'s ``state_dict`` for a retriever or a backbone, the default hooks of ``Grounding``)
or a protocol (sources and embodiments: any class with the methods). A kind that does not
subclass its base, leaves one of its abstract methods unimplemented, or lacks a protocol method is
refused by name, as a broken import is: ``ravla plugins`` lists it as failed with the reason and a
spec that names it gets a one-line error. Deeper behaviour (shapes, units, what a stage does with
it) is what the conformance kit, ``ravla.testing``, checks.

The interfaces are named by import path and imported only when a kind of their group loads, so
this module, like the registry, imports no model code.
"""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel


@dataclass(frozen=True)
class Interface:
    target: str  # "module:Class"
    subclass: bool  # True: a kind must subclass it; False: a protocol, a kind needs its methods

    @property
    def name(self) -> str:
        return self.target.replace(":", ".")

    def load(self) -> type:
        module, _, attr = self.target.partition(":")
        return getattr(importlib.import_module(module), attr)


INTERFACES: dict[str, Interface] = {
    "stores": Interface("ravla.store.base:Store", subclass=True),
    "sources": Interface("ravla.data.source:Source", subclass=False),
    "embodiments": Interface("ravla.embodiment:Embodiment", subclass=False),
    "backbones": Interface("ravla.backbones.base:Backbone", subclass=True),
    "retrievers": Interface("ravla.retrievers.base:Retriever", subclass=True),
    "indexes": Interface("ravla.index.base:Index", subclass=True),
    "grounding": Interface("ravla.grounding.base:Grounding", subclass=True),
    "heads": Interface("ravla.policy.head_base:ActionHead", subclass=True),
}


def protocol_methods(proto: type) -> list[str]:
    """The public methods a protocol declares (its own, in order)."""
    return [n for n, v in vars(proto).items() if not n.startswith("_") and callable(v)]


def plugin_problem(group: str, plugin: Any) -> str | None:
    """Why ``plugin`` (a loaded entry point) does not fit its group, in words; None when it fits.

    A plugin that is not a class (a factory function) is checked on what it builds
    (:func:`instance_problem`)."""
    options = getattr(plugin, "Options", None)
    if not (isinstance(options, type) and issubclass(options, BaseModel)):
        return "has no 'Options' model (a pydantic model; subclass ravla.registry.Options)"
    if not inspect.isclass(plugin) or group not in INTERFACES:  # a group without one yet: its Options only
        return None
    spec = INTERFACES[group]
    base = spec.load()
    if spec.subclass:
        if not issubclass(plugin, base):
            return f"does not subclass {spec.name}"
        missing = sorted(getattr(plugin, "__abstractmethods__", ()))
        if missing:
            return f"lacks method{'s' if len(missing) > 1 else ''} {', '.join(missing)} of {spec.name}"
        return None
    missing = [m for m in protocol_methods(base) if not callable(getattr(plugin, m, None))]
    if missing:
        return f"lacks method{'s' if len(missing) > 1 else ''} {', '.join(missing)} of {spec.name}"
    return None


def instance_problem(group: str, obj: Any) -> str | None:
    """Why an object a plugin built does not fit its group; None when it fits."""
    if group not in INTERFACES:
        return None
    spec = INTERFACES[group]
    base = spec.load()
    if spec.subclass:
        return None if isinstance(obj, base) else f"built a {type(obj).__name__}, not a {spec.name}"
    missing = [m for m in protocol_methods(base) if not callable(getattr(obj, m, None))]
    if missing:
        return f"built a {type(obj).__name__} that lacks method{'s' if len(missing) > 1 else ''} {', '.join(missing)}"
    return None
