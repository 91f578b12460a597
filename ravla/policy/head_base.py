"""The action head's interface: the ``ravla.heads`` plugin group (docs/plugins.md).

A head maps H_t (the backbone's features the head attends to), the state s_t and the retrieved
context to an action chunk in normalised units, through the method's grounding scheme's hooks
(``ravla.grounding.base``: the memories it attends to, A^(0), the blend and the training target).
The built-in kind ``dit`` is GR00T N1.5's flow-matching DiT (``ravla.policy.head``).

Built as ``Head(options, feature_dim=D, state_dim=S, action_dim=A)``; ``options.horizon`` (or the
``horizon`` attribute) is its chunk length h, which must equal ``segments.horizon``. fit-policy
calls ``loss`` every step (and trains the module's parameters), saves ``state_dict()`` with the
method's checkpoint; the policy rebuilds the head from its kind, options and state and calls
``sample`` once per chunk.

A method names its head with ``methods[i].head: {kind, ...options}``; without one its head is the
DiT of the spec's top-level ``head`` section, started from the pretrained head.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch
from pydantic import BaseModel
from torch import Tensor, nn

from ravla.spec import (
    BUILTIN_HEAD as BUILTIN,  # "dit": the spec's top-level ``head`` section, ravla.policy.head.DiTHead
)


class ActionHead(nn.Module, ABC):
    Options: type[BaseModel]
    horizon: int  # h, the chunk length
    feature_dim: int  # D of H_t
    state_dim: int  # S
    action_dim: int  # A
    default_steps: int | None = None  # sampling steps when the policy is given none (flow heads)

    @abstractmethod
    def loss(
        self,
        grounding: Any,
        batch: Any,
        ctx: Any,
        rand_ctx: Any = None,
        adherence: Any = None,
        *,
        generator: torch.Generator | None = None,
        prior: Any = None,
        shard: Any = None,
    ) -> dict[str, Tensor]:
        """One training step's losses on ``batch`` (``ravla.policy.losses.Batch``, normalised) with its
        retrieved context ``ctx`` (a ``Context`` or None) and, for the contextual adherence loss, a
        random context ``rand_ctx`` and the method's ``adherence`` (an ``AdherenceSpec`` or None):
        ``{"loss": what to minimise, "rel": ..., ...}`` (every entry is logged). Random draws come
        from ``generator``; ``shard`` is this process's part of a global batch (torchrun)."""

    @abstractmethod
    def sample(
        self,
        features: Tensor,
        mask: Tensor | None,
        state: Tensor,
        ctx: Any,
        grounding: Any,
        prior: Any = None,
        *,
        steps: int | None = None,
        velocity_scale: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """The executed chunk (B, h, A) in normalised units for H_t (B, T, D) with its mask (B, T),
        s_t (B, S) and the context; ``prior``, ``steps`` and ``velocity_scale`` are the method's."""


def build_head(
    kind: str,
    options: dict[str, Any] | BaseModel,
    *,
    feature_dim: int,
    state_dim: int,
    action_dim: int,
    where: str = "head",
) -> ActionHead:
    """A head of ``kind`` from its options (a dict, as a checkpoint keeps them, or the Options).

    The built-in ``dit`` is ravla's own class, built without the registry (a checkpoint of every
    method before heads were a group names no kind and is a DiT); any other kind is looked up in
    ``ravla.heads``."""
    from ravla.registry import PluginSpec, registry

    dims = {"feature_dim": feature_dim, "state_dim": state_dim, "action_dim": action_dim}
    if kind == BUILTIN:
        from ravla.policy.head import DiTHead

        opts = options if isinstance(options, DiTHead.Options) else DiTHead.Options.model_validate(options)
        return DiTHead(opts, **dims)
    reg = registry()
    spec = (
        PluginSpec(kind, options)
        if isinstance(options, BaseModel)
        else reg.options("heads", {"kind": kind, **options}, where=where)
    )
    return reg.build("heads", spec, **dims)
