"""Lazy public names for a package ``__init__`` (PEP 562): imported on first use, so that importing
the package (``equiform``, ``datamodules``, ``equiform.geometry``) does not import torch."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable, Mapping
from typing import Any


def lazy_exports(package: str, names: Mapping[str, str], public: Iterable[str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: ``names`` maps a public name to its defining module
    (``"module:attribute"`` where the module calls it by another name).

    The first lookup of a name imports its module and stores the value in the package, so later
    lookups are plain attribute reads.
    """
    public = tuple(public)

    def __getattr__(name: str) -> Any:
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module, _, attribute = module.partition(":")
        value = getattr(importlib.import_module(module), attribute or name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *public})

    return __getattr__, __dir__
