"""A tiny real compose on the memory store: the toy reacher, two demonstrations per task, two
training steps per stage, one rollout per held-out task — every stage the spec has, in seconds.

The conformance checks run a plugin through it; a plugin's own tests may too::

    with as_kind("retrievers", MyRetriever) as kind:
        run = tiny_compose(tiny_spec(retriever={"kind": kind}))
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from ravla.registry import registry
from ravla.testing.toy import ToyEmbodiment

EMBODIMENT = "conformance-toy"  # the toy reacher's kind while a tiny compose runs
TRAIN = ["reach-left", "reach-right", "reach-down"]
HELD_OUT = ["reach-up"]
UNTIL = "evaluate"

BACKBONE = {"kind": "tiny", "token_dim": 32, "dim": 32, "heads": 2, "grid": 2, "resize": 16, "text_tokens": 8}
METHODS = [
    {"name": "vanilla", "grounding": {"kind": "none"}},
    {"name": "ra-vla", "grounding": {"kind": "pairwise"}, "adherence": {}},
]


@contextmanager
def as_kind(group: str, plugin: Any, kind: str | None = None) -> Iterator[str]:
    """The kind name under which ``plugin`` is installed in ``group``; a class that is not installed
    (a plugin still in development) is added to the registry in this process for the duration."""
    reg = registry()
    for info in reg.info(group):
        if info.plugin is plugin:
            yield info.kind
            return
    name = kind or f"conformance-{getattr(plugin, '__name__', 'plugin').lower()}"
    reg.add(group, name, plugin, distribution="ravla.testing")
    try:
        yield name
    finally:
        reg.remove(group, name)


def tiny_spec(
    *,
    backbone: dict[str, Any] | None = None,
    retriever: dict[str, Any] | None = None,
    index: dict[str, Any] | None = None,
    methods: list[dict[str, Any]] | None = None,
    **sections: Any,
) -> Any:
    """A spec of the tiny compose; the plugin sections as ``{kind, ...options}`` (``methods`` as the
    spec's list), any other top-level section replacing the default one."""
    from ravla.spec import spec_from_dict

    steps = {"steps": 2, "batch_size": 16, "lr": 1e-3, "threads": 1}
    raw: dict[str, Any] = {
        "name": "conformance",
        "seed": 0,
        "device": "cpu",
        "store": {"kind": "memory"},
        "embodiment": {"kind": EMBODIMENT},
        "tasks": {"train": TRAIN, "held_out": HELD_OUT},
        "source": {"kind": "scripted", "demos_per_task": 2},
        "context": {"demos_per_task": 2},
        "backbone": backbone or BACKBONE,
        "retriever": retriever or {"kind": "visual"},
        "index": index or {"kind": "exact"},
        "methods": methods or copy.deepcopy(METHODS),
        "head": {"layers": 2, "hidden": 32, "heads": 2},
        "pretrain": steps,
        "fit_retriever": steps,
        "fit_policy": steps,
        "evaluate": {
            "trials_per_task": 1,
            "sctx_samples": 4,
            "latency_runs": 0,
            "videos": False,
            "max_steps": 16,
            "threads": 1,
        },
        **sections,
    }
    with as_kind("embodiments", ToyEmbodiment, EMBODIMENT):
        return spec_from_dict(raw, source="tiny compose")


@dataclass
class TinyRun:
    spec: Any
    store: Any
    embodiment: ToyEmbodiment
    summaries: dict[str, dict[str, Any]] = field(default_factory=dict)  # per stage that ran


def tiny_compose(spec: Any, *, until: str = UNTIL, what: str = "the plugin") -> TinyRun:
    """Run ``spec`` stage by stage on a fresh memory store; a stage that raises is an AssertionError
    naming the stage and ``what`` was being checked."""
    import torch

    from ravla.runner import STAGE_NAMES, compose
    from ravla.store.memory import MemoryStore

    store = MemoryStore(name=spec.name)
    run = TinyRun(spec, store, ToyEmbodiment())
    threads = torch.get_num_threads()  # the stages set their own; the caller's comes back after
    with as_kind("embodiments", ToyEmbodiment, EMBODIMENT), _restore_threads(threads):
        for stage in STAGE_NAMES[: STAGE_NAMES.index(until) + 1]:
            try:
                results = compose(spec, until=stage, store=store, embodiment=run.embodiment)
            except Exception as exc:
                raise AssertionError(
                    f"{what}: the tiny compose failed in stage {stage}: {type(exc).__name__}: {exc}"
                ) from exc
            last = results[-1]
            assert last.name == stage and last.status == "ran", (
                f"{what}: stage {stage} did not run in the tiny compose ({last.name}: {last.status})"
            )
            run.summaries[stage] = last.summary
    return run


@contextmanager
def _restore_threads(n: int) -> Iterator[None]:
    import torch

    try:
        yield
    finally:
        torch.set_num_threads(n)
