"""The one error type for user mistakes.

A ``RavlaError`` message names the thing to fix and, where there are choices, the choices. The CLI
prints it as one line and exits with status 2; any other exception is a bug in ravla. The class is
defined in the light ``ravla_client`` package, so that the robot side raises the same type.
"""

from __future__ import annotations

from ravla_client.errors import RavlaError

__all__ = ["RavlaError"]
