"""Re-exported from :mod:`equiform.errors` (the one error base)."""

from equiform.errors import DatasetError, DatasetKeyError, DatasetNotFoundError

__all__ = ["DatasetError", "DatasetKeyError", "DatasetNotFoundError"]
