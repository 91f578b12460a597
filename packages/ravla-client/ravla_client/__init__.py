"""ravla's robot-side client: talk to a ``ravla serve`` policy server without torch.

    from ravla_client import PolicyClient, run_episode
    policy = PolicyClient("ws://gpu-node:8000", token="...")
    stats = run_episode(env, policy, max_steps=300, replan_every=8, hz=10.0)

``protocol`` is the wire (msgpack-numpy, openpi's form and ravla's envelope), ``BasePolicy`` the
interface a control loop drives, ``run_episode`` that loop.
"""

from ravla_client.client import PolicyClient
from ravla_client.errors import RavlaError
from ravla_client.loop import run_episode
from ravla_client.policy import BasePolicy
from ravla_client.protocol import ProtocolError

__version__ = "0.1.0"
__all__ = ["BasePolicy", "PolicyClient", "ProtocolError", "RavlaError", "run_episode", "__version__"]
