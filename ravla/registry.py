"""Plugin kinds, discovered through entry points.

Every variable part of ravla is a *kind* in one of eight entry-point groups. A plugin is a class
(or factory) with an ``Options`` attribute, a pydantic model with ``extra="forbid"``; it is built as
``plugin(options, **context)``. Built-ins are declared in ravla's own ``pyproject.toml`` exactly as
a third-party package declares its own, so both take the same path.

A plugin that fails to import, or does not fit its group's interface (``ravla.interfaces``: its
base class or protocol, and its ``Options`` model), is recorded with its error and reported by
``ravla plugins``; it does not stop the other plugins from loading.
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint, entry_points
from typing import Any, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ravla.errors import RavlaError
from ravla.interfaces import instance_problem, plugin_problem

log = logging.getLogger(__name__)

GROUPS: dict[str, str] = {
    "stores": "ravla.stores",
    "sources": "ravla.sources",
    "embodiments": "ravla.embodiments",
    "backbones": "ravla.backbones",
    "retrievers": "ravla.retrievers",
    "indexes": "ravla.indexes",
    "grounding": "ravla.grounding",
    "heads": "ravla.heads",
}

SINGULAR = {
    "stores": "store",
    "sources": "source",
    "embodiments": "embodiment",
    "backbones": "backbone",
    "retrievers": "retriever",
    "indexes": "index",
    "grounding": "grounding",
    "heads": "head",
}


class Options(BaseModel):
    """Base of every plugin's options model: unknown keys are an error, not ignored."""

    model_config = ConfigDict(extra="forbid", validate_default=True)


DATA_NEUTRAL = "data_neutral"  # json_schema_extra key of an option that does not change what a stage makes


def data_neutral(default: Any, **field: Any) -> Any:
    """A ``Field`` for an option that changes how a stage runs, not what it makes (a pool size, a
    cache): stage hashes read it at its default, so overriding it on an existing store neither
    re-runs a stage nor refuses the store. ``keep_envs: int = data_neutral(2, ge=0)``."""
    return Field(default, json_schema_extra={DATA_NEUTRAL: True}, **field)


@dataclass
class PluginInfo:
    group: str  # short group name, e.g. "retrievers"
    kind: str
    distribution: str  # the installed distribution that declares the entry point
    target: str  # "module:attr"
    plugin: Any = None  # the loaded class, or None when loading failed
    error: str | None = None  # why loading failed
    mismatch: bool = False  # it loaded but does not fit its group's interface (``error`` says how)


@dataclass
class Registry:
    """The installed plugins of every group, loaded lazily on first use."""

    _plugins: dict[str, dict[str, PluginInfo]] = field(default_factory=dict)
    generation: int = 0  # bumped by add / remove: what was built from the kinds (the spec's unions) is stale

    def _entry_points(self, group: str) -> dict[str, PluginInfo]:
        if group not in GROUPS:
            raise RavlaError(f"unknown plugin group '{group}'; groups: {', '.join(GROUPS)}")
        if group not in self._plugins:
            found: dict[str, PluginInfo] = {}
            for ep in entry_points(group=GROUPS[group]):
                dist = ep.dist.name if ep.dist is not None else "?"
                if ep.name in found and found[ep.name].distribution != dist:
                    log.warning(
                        "%s kind '%s' is declared by both %s and %s; using %s",
                        group,
                        ep.name,
                        found[ep.name].distribution,
                        dist,
                        found[ep.name].distribution,
                    )
                    continue
                found[ep.name] = PluginInfo(group, ep.name, dist, ep.value)
            self._plugins[group] = dict(sorted(found.items()))
        return self._plugins[group]

    def distributions(self) -> list[str]:
        """The distributions that declare plugins in any group, ravla's own included (sorted)."""
        return sorted({info.distribution for g in GROUPS for info in self._entry_points(g).values()})

    def kinds(self, group: str) -> list[str]:
        return list(self._entry_points(group))

    def info(self, group: str) -> list[PluginInfo]:
        """Every declared kind of a group, each loaded (or with its load error)."""
        infos = list(self._entry_points(group).values())
        for info in infos:
            self._load(info)
        return infos

    def _load(self, info: PluginInfo) -> Any:
        if info.plugin is None and info.error is None:
            try:
                info.plugin = EntryPoint(info.kind, info.target, GROUPS[info.group]).load()
                problem = plugin_problem(info.group, info.plugin)
                if problem:
                    info.plugin, info.error, info.mismatch = None, problem, True
            except Exception as exc:  # a broken plugin must not break the others
                info.plugin = None
                info.error = f"{type(exc).__name__}: {exc}"
                log.debug(
                    "plugin %s '%s' (%s) failed to load: %s", info.group, info.kind, info.distribution, info.error
                )
        return info.plugin

    def get(self, group: str, kind: str, *, where: str | None = None) -> Any:
        """The plugin class for ``kind``; a clear error names the installed kinds otherwise."""
        plugins = self._entry_points(group)
        where = where or group
        if kind not in plugins:
            installed = ", ".join(plugins) or "none"
            raise RavlaError(
                f"unknown {SINGULAR[group]} '{kind}'; installed: {installed}",
                where=where,
            )
        info = plugins[kind]
        plugin = self._load(info)
        if plugin is None and info.mismatch:
            raise RavlaError(f"{SINGULAR[group]} '{kind}' ({info.distribution}) {info.error}", where=where)
        if plugin is None:
            raise RavlaError(
                f"{group} kind '{kind}' from {info.distribution} failed to load: {info.error}", where=where
            )
        return plugin

    def options(self, group: str, section: dict[str, Any], *, where: str) -> PluginSpec[BaseModel]:
        """Validate a ``{kind, ...options}`` section against its plugin's options model."""
        if not isinstance(section, dict):
            raise RavlaError(f"expected a mapping with 'kind', got {type(section).__name__}", where=where)
        if "kind" not in section:
            raise RavlaError(f"missing 'kind'; installed: {', '.join(self.kinds(group)) or 'none'}", where=where)
        body = dict(section)
        kind = body.pop("kind")
        if not isinstance(kind, str):
            raise RavlaError(f"'kind' must be a string, got {kind!r}", where=f"{where}.kind")
        plugin = self.get(group, kind, where=f"{where}.kind")
        try:
            opts = plugin.Options.model_validate(body)
        except ValidationError as exc:
            loc, msg = first_error(exc)
            raise RavlaError(msg, where=f"{where}.{loc}" if loc else where) from None
        return PluginSpec(kind=kind, options=opts)

    def build(self, group: str, spec: PluginSpec[BaseModel], **context: Any) -> Any:
        plugin = self.get(group, spec.kind)
        obj = plugin(spec.options, **context)
        if not inspect.isclass(plugin):  # a factory: what it built is checked instead
            problem = instance_problem(group, obj)
            if problem:
                info = self._entry_points(group)[spec.kind]
                raise RavlaError(f"{SINGULAR[group]} '{spec.kind}' ({info.distribution}) {problem}")
        return obj

    def add(self, group: str, kind: str, plugin: Any, *, distribution: str = "in-process") -> PluginInfo:
        """Make ``plugin`` the kind ``kind`` of ``group`` in this process, as if installed (the
        conformance kit checks a class this way before it is packaged); checked as a loaded one."""
        info = PluginInfo(group, kind, distribution, f"{plugin.__module__}:{plugin.__qualname__}")
        problem = plugin_problem(group, plugin)
        info.plugin, info.error, info.mismatch = (None, problem, True) if problem else (plugin, None, False)
        self._entry_points(group)[kind] = info
        self.generation += 1
        return info

    def remove(self, group: str, kind: str) -> None:
        """Forget a kind added with :meth:`add` (or an installed one, until ``reset_registry``)."""
        self._entry_points(group).pop(kind, None)
        self.generation += 1


OptionsT = TypeVar("OptionsT", bound=BaseModel)


@dataclass(frozen=True)
class PluginSpec(Generic[OptionsT]):
    """A validated ``{kind, ...options}`` section: ``options`` is an instance of the kind's own
    ``Options`` model (``PluginSpec[ZarrStore.Options]``)."""

    kind: str
    options: OptionsT

    def dump(self) -> dict[str, Any]:
        return {"kind": self.kind, **self.options.model_dump(mode="json")}


def first_error(exc: ValidationError) -> tuple[str, str]:
    """The dotted location and a one-line message of a pydantic error's first entry."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    msg = "extra field not permitted" if err["type"] == "extra_forbidden" else err["msg"]
    return loc, msg


_registry: Registry | None = None


def registry() -> Registry:
    """The process-wide registry (entry points are read once)."""
    global _registry
    if _registry is None:
        _registry = Registry()
    return _registry


def reset_registry() -> None:
    """Forget what was discovered, e.g. after installing a plugin in the same process."""
    global _registry
    _registry = None
