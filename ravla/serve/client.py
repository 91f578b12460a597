"""The policy client, from the ``ravla-client`` distribution (numpy, msgpack, websockets; no torch).

Kept so that ``from ravla.serve.client import PolicyClient`` goes on working; new code imports
``ravla_client``.
"""

from ravla_client.client import PolicyClient

__all__ = ["PolicyClient"]
