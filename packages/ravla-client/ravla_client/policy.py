"""What a control loop drives: ``infer``, ``reset``, ``metadata`` (openpi's ``BasePolicy``, plus metadata)."""

from __future__ import annotations

import abc
from typing import Any


class BasePolicy(abc.ABC):
    """A policy as a robot sees it, in-process or behind a server.

    ``infer(obs)`` takes ``{"images": {camera: uint8 (H, W, 3)}, "state": float32 (S,),
    "instruction": str}`` and returns at least ``{"actions": float32 (h, A)}``.
    """

    @abc.abstractmethod
    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """One action chunk for one observation."""

    def reset(self) -> None:  # noqa: B027  (optional: a policy without episode state keeps it)
        """Start a new episode (a policy without episode state does nothing)."""

    def metadata(self) -> dict[str, Any]:
        """The policy's spec: action/state dims, cameras, image size, horizon, normalisation."""
        return {}
