"""The command line's own error: bad arguments or a failed step, printed without a traceback (exit 2)."""

from __future__ import annotations

from lifcore.errors import LifError


class CliError(LifError):
    """An error meant for the user: printed without a traceback, exit status 2."""
