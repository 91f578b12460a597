"""What the stages cache in the store for later stages and for ``load_policy``: the encode stage's
per-segment arrays (``encode/<split>/``) and the names of the context buffers (``fit-retriever``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# the arrays the encode stage caches per split, one ``<name>.npy`` each
ARRAYS = ("tokens", "token_mask", "is_text", "features", "states", "chunks", "mask", "episode", "t", "task", "frame")
DEFAULT = "default"  # the id of the spec's own retriever (a method's own one: <kind>-<hash of its options>)


def save_split(d: Path, arrays: dict[str, np.ndarray], instructions: list[str], present: tuple[str, ...] = ()) -> None:
    """Every array of a split into ``d``; ``present``: arrays already there (a hard link), not written."""
    d.mkdir(parents=True, exist_ok=True)
    for name in ARRAYS:
        if name in present:
            if not (d / f"{name}.npy").is_file():
                raise FileNotFoundError(d / f"{name}.npy")
            continue
        np.save(d / f"{name}.npy", arrays[name])
    (d / "instructions.txt").write_text("\n".join(instructions))


def load_split(d: Path) -> dict[str, np.ndarray]:
    """The cached arrays of one split; ``task`` as str. Memory-mapped where large."""
    out = {n: np.load(d / f"{n}.npy", mmap_mode="r" if n in ("tokens", "features") else None) for n in ARRAYS}
    return out


def buffer_name(split: str, rid: str) -> str:
    """The context buffer of ``split`` keyed by retriever ``rid``: ``train``, ``context@<rid>``, ..."""
    return split if rid == DEFAULT else f"{split}@{rid}"
