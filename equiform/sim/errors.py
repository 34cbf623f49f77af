"""Re-exported from :mod:`equiform.errors` (the one error base)."""

from equiform.errors import UnknownTaskError, UserInputError

__all__ = ["UnknownTaskError", "UserInputError"]
