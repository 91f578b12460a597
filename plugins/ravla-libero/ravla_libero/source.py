"""``source: {kind: libero-scripted}``: demonstrations from the LIBERO scripted experts.

The core ``scripted`` source already works with this embodiment (it calls ``Libero.expert(env)``);
this kind is the same rollout loop, refusing any embodiment but LIBERO and building a default
LIBERO embodiment when it is used outside a spec (e.g. from Python). Train and context seeds
draw fresh placements from each task's bddl samplers, so no demonstration starts at one of the 50
evaluation init states (see :mod:`ravla_libero.env`).
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

from ravla.data.scripted import ScriptedSource
from ravla.errors import RavlaError


class LiberoScriptedSource(ScriptedSource):
    class Options(ScriptedSource.Options):
        demos_per_task: int = Field(20, ge=1)  # the 20 demonstrations per training task
        max_attempts_per_demo: int = Field(2, ge=1)  # experts succeed ≥ 80 %: two seeds per wanted demo

    def __init__(self, options: LiberoScriptedSource.Options | None = None, *, embodiment: Any = None, **context: Any):
        from ravla_libero.embodiment import Libero

        if embodiment is None:
            embodiment = Libero()
        if not isinstance(embodiment, Libero):
            raise RavlaError(
                f"libero-scripted needs the libero embodiment, got {type(embodiment).__name__}; "
                "use source kind 'scripted' for other embodiments",
                where="source.kind",
            )
        super().__init__(options or LiberoScriptedSource.Options(), embodiment=embodiment, **context)
