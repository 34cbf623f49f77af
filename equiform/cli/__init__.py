"""The `equiform` command: :func:`main` (:mod:`equiform.cli.commands`), also ``python -m equiform.cli``."""

from equiform.cli.commands import main

__all__ = ["main"]
