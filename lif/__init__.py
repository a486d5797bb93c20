"""The ``lif`` command line: the only package that combines the others."""

from lifcore import __version__

__all__ = ["__version__"]
