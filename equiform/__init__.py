"""EquiForm: SE(3)-equivariant, noise-robust point-cloud robot policies on PyTorch Lightning."""

from equiform.config import build_policy
from equiform.policy import EquiFormPolicy
from equiform.schema import Schema, get_schema

__all__ = ["EquiFormPolicy", "Schema", "build_policy", "get_schema"]
__version__ = "0.1.0"
