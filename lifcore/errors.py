"""The one base of the errors our packages raise for their users.

Each package raises its own error types (``edge.config.ConfigError``, ``gcs.store.StoreError``, ...),
all subclasses of :class:`LifError` and of the builtin they refine (``ValueError``, ``RuntimeError``),
so a library caller catches what it knows and only the command line (:mod:`lif.cli`) turns any
``LifError`` into a message and an exit status.
"""

from __future__ import annotations


class LifError(Exception):
    """An error whose message is meant for the user (no traceback needed)."""
