"""The `equiform` command (:func:`equiform.cli.main.main`; ``equiform.cli:main`` as before)."""

from equiform.cli.main import main

__all__ = ["main"]
