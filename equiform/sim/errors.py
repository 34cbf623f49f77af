"""Errors the CLI prints as one message (exit code 2) instead of a traceback."""

from __future__ import annotations


class UserInputError(ValueError):
    """Bad user input: unknown task, unreadable or wrong-layout file, incompatible checkpoint."""


class UnknownTaskError(UserInputError, KeyError):
    """An unknown task name (also a KeyError for dict-like callers)."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""
