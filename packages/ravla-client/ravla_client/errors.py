"""The one error type for user mistakes, shared by the client and ravla itself.

A ``RavlaError`` message names the thing to fix and, where there are choices, the choices. ravla's
CLI prints it as one line and exits with status 2; any other exception is a bug. It lives here, in
the light package, so that a robot computer catches the same type the server's side raises.
"""

from __future__ import annotations


class RavlaError(Exception):
    """A mistake in a spec, a file, an argument or a request that the user can fix."""

    def __init__(self, message: str, *, where: str | None = None):
        self.where = where
        super().__init__(f"{where}: {message}" if where else message)
