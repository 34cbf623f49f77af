"""Building a policy from a plain config dict (the ``model:`` section of a YAML config)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lightning.pytorch.cli import instantiate_module
from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters_context

from equiform.policy import EquiFormPolicy


def build_policy(model_config: Mapping[str, Any]) -> EquiFormPolicy:
    """Instantiate ``EquiFormPolicy`` from its init args (stages as ``class_path``/``init_args``).

    The config is recorded as the policy's hyperparameters exactly as LightningCLI records it,
    so ``EquiFormPolicy.load_from_checkpoint`` can rebuild the policy from a checkpoint alone.
    """
    cfg = dict(model_config.get("init_args", model_config))
    with _given_hyperparameters_context(hparams=dict(cfg), instantiator="lightning.pytorch.cli.instantiate_module"):
        return instantiate_module(EquiFormPolicy, cfg)
