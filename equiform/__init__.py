"""EquiForm: SE(3)-equivariant, noise-robust point-cloud robot policies on PyTorch Lightning.

``import equiform`` is cheap: the public names below are imported on first use (PEP 562), so the
``equiform`` command and ``equiform.errors`` do not pay for torch and Lightning.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from equiform.lazy import lazy_exports
from equiform.version import __version__

if TYPE_CHECKING:
    from equiform.model.policy import EquiFormPolicy
    from equiform.model.schema import Schema, get_schema

__all__ = ["EquiFormPolicy", "Schema", "get_schema", "__version__"]

# public name -> the module that defines it
_LAZY = {
    "EquiFormPolicy": "equiform.model.policy",
    "Schema": "equiform.model.schema",
    "get_schema": "equiform.model.schema",
}


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, __all__)
