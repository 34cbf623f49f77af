"""EquiForm: SE(3)-equivariant, noise-robust point-cloud robot policies on PyTorch Lightning."""

from equiform.policy import EquiFormPolicy
from equiform.schema import Schema, get_schema

__all__ = ["EquiFormPolicy", "Schema", "get_schema"]
__version__ = "0.1.0"
