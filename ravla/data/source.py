"""Where demonstrations come from (entry-point group ``ravla.sources``).

A source is built as ``Source(options, embodiment=<Embodiment or None>)`` and yields episodes; the
``collect`` stage appends them to the episode store. Sources that make demonstrations (a scripted
expert) are asked for ``per_task`` successful episodes of each task, seeds counting up from
``seed_base``; sources that read files (LIBERO hdf5, LeRobot) yield what the files hold, filtered
to ``tasks`` when the file names its tasks.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

from ravla.data.episode import Episode


@runtime_checkable
class Source(Protocol):
    def episodes(self, tasks: list[str], *, split: str, per_task: int, seed_base: int) -> Iterator[Episode]:
        """Episodes of ``tasks`` with ``meta.split = split``; failures are not yielded."""
        ...

    def stats(self) -> dict[str, dict[str, int]]:
        """Per task: ``{"kept": n, "discarded": n}`` of the episodes produced so far."""
        ...
