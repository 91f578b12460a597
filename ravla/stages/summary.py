"""One short line per stage summary, the line ``ravla compose`` prints for the stage in its table.

A stage's summary (the dict its ``run`` returns, kept in its manifest) holds every number; its line
says what a user looks for, rounded: ``20 steps on 194 segments, loss 2.11 → 1.16``. Each stage
module writes its own (``summary_line(summary) -> str``); :func:`line` picks it, and falls back to
the summary's scalars, rounded, for a summary it cannot read (one written by another ravla).
"""

from __future__ import annotations

import importlib
import logging
import math
from typing import Any

log = logging.getLogger(__name__)


def line(stage: str, summary: dict[str, Any]) -> str:
    """Stage ``stage``'s summary as one line ('' for an empty one)."""
    from ravla.stages import STAGES

    if not summary:
        return ""
    target = next((s.target for s in STAGES if s.name == stage), None)
    module = importlib.import_module(target.split(":")[0]) if target else None
    own = getattr(module, "summary_line", None)
    if own is not None:
        try:
            return str(own(summary))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:  # a summary of another shape
            log.debug("%s: summary line: %s", stage, exc)
    return scalars(summary)


def scalars(summary: dict[str, Any]) -> str:
    """The summary's scalar entries, numbers rounded: ``steps 20, loss_last 1.16``."""
    return ", ".join(f"{k} {num(v)}" for k, v in summary.items() if not isinstance(v, (dict, list)) and k != "table")


def num(x: Any) -> str:
    """A number for a reader: integers as they are, others to 3 significant digits (``1.46``,
    ``0.0531``, ``33``; ``1235`` from 100 up)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return str(x)
    if isinstance(x, int) or (math.isfinite(x) and x == int(x) and abs(x) < 1e15):
        return str(int(x))
    if not math.isfinite(x):
        return str(x)
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


def loss_change(summary: dict[str, Any]) -> str:
    """``loss 2.11 → 1.16`` (the means of the first and last 10 % of the steps), '' without them."""
    first, last = summary.get("loss_first"), summary.get("loss_last")
    if first is None or last is None:
        return ""
    return f"loss {num(first)} → {num(last)}"


def size(n_bytes: float) -> str:
    """``1.2 MB``, ``340 kB``, ``12 B``."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.3g} {unit}"
    return f"{int(n_bytes)} B"


def percent(rate: float) -> str:
    """``33%`` of a rate in [0, 1]."""
    return f"{100 * rate:.0f}%"
