"""The package version (one place: `equiform.__version__` and the weights' metadata read it)."""

__version__ = "0.1.0"
