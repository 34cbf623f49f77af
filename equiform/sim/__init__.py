"""Simulation: MimicGen-style robosuite tasks, camera point clouds, scripted experts, dataset
generation and conversion, rollout evaluation.

Importing this package selects the headless GL backend (``MUJOCO_GL``, see :mod:`equiform.sim.gl`)
before MuJoCo is imported. Needs the ``sim`` extra: ``pip install -e ".[sim]"``.
"""

from equiform.sim.gl import configure_gl

configure_gl()

from equiform.sim.recipe import SimulatedDemos  # noqa: E402  (the datamodule's data.recipe)

__all__ = ["SimulatedDemos", "configure_gl"]
