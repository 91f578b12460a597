"""ravla's robot-side client: talk to a ``ravla serve`` policy server without torch.

    from ravla_client import PolicyClient, run_episode
    policy = PolicyClient("ws://gpu-node:8000", token="...")
    stats = run_episode(env, policy, max_steps=300, replan_every=8, hz=10.0)

``protocol`` is the wire (msgpack-numpy, openpi's form and ravla's envelope), ``BasePolicy`` the
interface a control loop drives, ``run_episode`` that loop.

The names are imported when first used: ``ravla_client.errors`` (what ravla's CLI imports at
start-up for ``RavlaError``) then does not pull in numpy, msgpack and websockets.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ravla_client.client import PolicyClient
    from ravla_client.errors import RavlaError
    from ravla_client.loop import run_episode
    from ravla_client.policy import BasePolicy
    from ravla_client.protocol import ProtocolError

__version__ = "0.1.0"
__all__ = ["BasePolicy", "PolicyClient", "ProtocolError", "RavlaError", "run_episode", "__version__"]

_WHERE = {
    "PolicyClient": "ravla_client.client",
    "RavlaError": "ravla_client.errors",
    "run_episode": "ravla_client.loop",
    "BasePolicy": "ravla_client.policy",
    "ProtocolError": "ravla_client.protocol",
}


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'ravla_client' has no attribute '{name}'")
    value = getattr(importlib.import_module(_WHERE[name]), name)
    globals()[name] = value  # once: the next look-up is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
