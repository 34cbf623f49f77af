"""The one error base of the project.

An :class:`EquiFormError` is a problem the user can fix (a bad flag, a wrong-layout file, an
incompatible checkpoint). Its message names the thing (file, key, CLI flag), the expected and the
actual value, and what to do. The ``equiform`` command prints it as one line and exits with
status 2; ``--debug`` shows the traceback too. Each class also derives from the builtin exception
a Python caller would expect (``ValueError``, ``KeyError``, ``FileNotFoundError``).
"""

from __future__ import annotations


class EquiFormError(Exception):
    """A user-fixable problem; ``str()`` is the message exactly as written (no ``KeyError`` repr)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class UserInputError(EquiFormError, ValueError):
    """Bad user input: an invalid flag or argument value, an unknown task, an incompatible file."""


class UnknownTaskError(UserInputError, KeyError):
    """An unknown task name (also a ``KeyError`` for dict-like callers)."""


class DatasetError(EquiFormError, ValueError):
    """An episode store that is inconsistent, corrupted or does not fit the schema."""


class DatasetKeyError(DatasetError, KeyError):
    """A key the schema or the caller needs is missing from a store."""


class DatasetNotFoundError(EquiFormError, FileNotFoundError):
    """The configured dataset does not exist; the message says how to create one."""


class CheckpointError(EquiFormError, ValueError):
    """A checkpoint or zoo entry that cannot be loaded safely (corrupt, foreign, mismatched)."""


def one_line(text: str) -> str:
    """``text`` on one line: the lines of a multi-line message (jsonargparse's) joined by spaces."""
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


class MissingExtraError(EquiFormError, ModuleNotFoundError):
    """A command needs an optional extra that is not installed (e.g. ``sim``: robosuite, mujoco)."""

    def __init__(self, extra: str, module: str | None, what: str) -> None:
        super().__init__(f"{what} needs the '{extra}' extra (missing module {module!r}): pip install -e '.[{extra}]' "
                         f"(or pip install 'equiform[{extra}]')")
        self.name = module

