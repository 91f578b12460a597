"""The one error type for user mistakes.

A ``RavlaError`` message names the thing to fix and, where there are choices, the choices. The CLI
prints it as one line and exits with status 2; any other exception is a bug in ravla.
"""

from __future__ import annotations


class RavlaError(Exception):
    """A mistake in a spec, a file or an argument that the user can fix."""

    def __init__(self, message: str, *, where: str | None = None):
        self.where = where
        super().__init__(f"{where}: {message}" if where else message)
