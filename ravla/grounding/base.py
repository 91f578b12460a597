"""How retrieved context reaches the policy (sec. 3.1, appendix D; docs/model.md).

A grounding scheme decides

* whether the retrieved segments enter the **backbone's** input sequence beside the current
  observation, H_t = f_φ(V_t, L, D_ret) (``conditions_backbone``: RAEA and RICL, appendix D), or
  reach the **head** only, each encoded into memory tokens (its features H', state s' and action
  chunk A'; see ``ravla.policy.head``) that the scheme hands to the DiT's cross-attention layers
  (``layer_memories``: pairwise grounding, RA-VLA);
* what the backbone reads (``backbone_input``: the observation's tokens, followed by the retrieved
  segments' through the method's prompt encoder when the scheme ``conditions_backbone``);
* how A^(0) is drawn (``initial``, from the head's ε and the method's ``prior``; ``default_prior``
  where the method names none: ``ravla.grounding.prior``);
* whether the head's output is blended with the nearest segment's chunk (``interpolation``, from
  which ``weight``, ``output`` — the executed chunk — and ``target`` — what the head is trained to
  produce — follow: RICL), or replaced by it (``replay``).

The head and the stages call these hooks and nothing scheme-specific: a scheme's behaviour is its
own module's.

Padded or missing segments arrive with their mask False and stay masked inside attention.

Built as ``Grounding(options)``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Literal

import torch
from pydantic import Field
from torch import Tensor

from ravla.grounding import prior as _prior
from ravla.registry import Options as _Options
from ravla.spec import PriorSpec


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


class PromptOptions(GroundingOptions):
    """Options of the schemes that put the retrieved segments in the backbone's prompt (appendix D)."""

    # backbone: H_t = f_φ(V_t, L, D_ret), as appendix D. head: the segments are concatenated in the
    # head's cross-attention memory instead, H_t = f_φ(V_t, L) (this project's earlier reading; at
    # K = 1 that is pairwise grounding without its loss), kept for comparison
    route: Literal["backbone", "head"] = "backbone"


class Grounding(ABC):
    Options = GroundingOptions
    uses_context: bool = True  # False: the head never sees retrieved segments (vanilla)
    default_prior: str = "gaussian"  # A^(0) unless methods[i].prior says otherwise: N(0, I) for the baselines
    needs_head: bool = True  # False: the output is not the head's (replay)

    def __init__(self, options: _Options | None = None, **_: object):
        self.options = options or self.Options()

    @property
    def k(self) -> int:
        return int(getattr(self.options, "k", 0))

    @abstractmethod
    def layer_memories(self, obs: Memory, ctx: SegmentMemory | None, n_cross: int) -> list[Memory]:
        """obs (B, T, C) + ctx (B, K, Ls, C) → one Memory per cross-attention layer, lowest first."""

    @property
    def conditions_backbone(self) -> bool:
        """True: the retrieved segments are part of the backbone's input sequence (appendix D)."""
        return False

    # -- what the backbone reads ---------------------------------------------------------------

    def backbone_input(self, query: Any, ctx: Any, prompt: Any = None) -> Any:
        """The TokenBatch the backbone fuses into H_t: the observation's tokens ``query`` (B, N, E),
        followed by the retrieved segments' — ``prompt(query, ctx)``, the method's prompt encoder
        (``ravla.policy.prompt``) — when the scheme conditions the backbone and there is context."""
        if not self.conditions_backbone or prompt is None or ctx is None:
            return query
        return prompt(query, ctx)

    # -- A^(0) ----------------------------------------------------------------------------------

    @classmethod
    def prior_spec(cls, prior: PriorSpec | None = None) -> PriorSpec:
        """The method's prior, or this scheme's default: ``default_prior`` without noise."""
        return prior or PriorSpec(kind=cls.default_prior)

    def initial(self, eps: Tensor, ctx: Any, prior: PriorSpec | None = None, *, train: bool) -> Tensor:
        """A^(0) (B, h, A) from the head's draw ε ~ N(0, I) (B, h, A), the context and the method's
        prior: ε for ``gaussian`` (or without context), the retrieved segments' mean chunk for
        ``retrieved-mean`` (+ noise·ε in training; ``ravla.grounding.prior``)."""
        return _prior.initial(eps, ctx, self.prior_spec(prior), train=train, uses_context=self.uses_context)

    # -- blending the nearest segment's chunk ---------------------------------------------------

    def interpolation(self, distance: Tensor) -> Tensor | None:
        """distance (B,) to the nearest retrieved segment → weight w (B,) of its chunk, or None."""
        return None

    # -- statistics fitted on the train buffer, saved with the method's checkpoint ---------------

    def fit(self, distance: Tensor) -> None:  # noqa: B027  (an optional hook: by default nothing to fit)
        """distance (N,) of every training sample to its nearest retrieved segment."""

    def state(self) -> dict[str, float]:
        return {}

    def load_state(self, state: dict[str, float]) -> None:  # noqa: B027  (an optional hook, like fit)
        pass

    # -- the chunk the policy executes ----------------------------------------------------------

    def weight(self, ctx: Any) -> Tensor | None:
        """Interpolation weight per sample (B, 1, 1), 0 where the first segment is missing; None: none."""
        if ctx is None or not self.uses_context:
            return None
        w = self.interpolation(ctx.distance)
        if w is None:
            return None
        return torch.where(ctx.valid[:, 0], w, torch.zeros_like(w))[:, None, None]

    def output(self, pi: Tensor, ctx: Any) -> Tensor:
        """The head's chunk π (B, h, A) → the executed chunk: w·A'_1 + (1 − w)·π, or π itself."""
        w = self.weight(ctx)
        return pi if w is None else w * ctx.chunks[:, 0] + (1 - w) * pi

    def target(self, actions: Tensor, ctx: Any) -> Tensor:
        """The chunk π must produce so that ``output`` gives ``actions``: (A − w·A'_1) / (1 − w)."""
        w = self.weight(ctx)
        return actions if w is None else (actions - w * ctx.chunks[:, 0]) / (1 - w)
