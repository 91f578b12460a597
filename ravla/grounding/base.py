"""How retrieved context reaches the action head (DESIGN.md §8).

The head encodes each of the K retrieved segments into memory tokens (its features H', state s'
and action chunk A'; see ``ravla.policy.head``). A grounding scheme then decides what memory each
of the DiT's cross-attention layers attends to, and whether the head's output is blended with the
nearest segment's chunk (RICL). Padded or missing segments arrive with their mask False and stay
masked inside attention.

Built as ``Grounding(options)``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from pydantic import Field
from torch import Tensor

from ravla.registry import Options as _Options


@dataclass
class Memory:
    """What one cross-attention layer attends to."""

    tokens: Tensor  # (B, L, C)
    mask: Tensor  # (B, L) bool, True = attend

    @property
    def length(self) -> int:
        return int(self.tokens.shape[1])


@dataclass
class SegmentMemory:
    """The K retrieved segments, encoded by the head."""

    tokens: Tensor  # (B, K, Ls, C)
    mask: Tensor  # (B, K, Ls) bool; a missing segment is all False

    @property
    def k(self) -> int:
        return int(self.tokens.shape[1])


def cat(a: Memory, tokens: Tensor, mask: Tensor) -> Memory:
    return Memory(torch.cat([a.tokens, tokens], dim=1), torch.cat([a.mask, mask], dim=1))


class GroundingOptions(_Options):
    k: int = Field(1, ge=1)  # retrieved segments K; one by default (sec. 4.1)


class Grounding(ABC):
    Options = GroundingOptions
    uses_context: bool = True  # False: the head never sees retrieved segments (vanilla)

    def __init__(self, options: _Options | None = None, **_: object):
        self.options = options or self.Options()

    @property
    def k(self) -> int:
        return int(getattr(self.options, "k", 0))

    @abstractmethod
    def layer_memories(self, obs: Memory, ctx: SegmentMemory | None, n_cross: int) -> list[Memory]:
        """obs (B, T, C) + ctx (B, K, Ls, C) → one Memory per cross-attention layer, lowest first."""

    def interpolation(self, distance: Tensor) -> Tensor | None:
        """distance (B,) to the nearest retrieved segment → weight w (B,) of its chunk, or None."""
        return None
