"""MimicGen's nut tasks on robosuite 1.5's ``NutAssembly`` / ``NutAssemblySquare``.

Placement bounds, read from MimicGen's ``mimicgen/envs/robosuite/nut_assembly.py``
(NVlabs/mimicgen; classes ``NutAssembly_D0``, ``Square_D0``, ``Square_D1``, ``Square_D2``). All
ranges are uniform, relative to the reference ``(0, 0, 0.82)`` (robosuite's ``table_offset`` of
these tasks), in metres and radians:

- **Nut Assembly D0** (``NutAssembly_D0``: robosuite's own sampler): square nut x ∈ [-0.115, -0.11],
  y ∈ [0.11, 0.225]; round nut x ∈ [-0.115, -0.11], y ∈ [-0.225, -0.11]; both yaw ∈ [0, 2π);
  pegs fixed where robosuite's ``PegsArena`` puts them (square peg1 at (0.23, 0.10), round peg2
  at (0.23, -0.10)). Success: each nut on its own peg (robosuite ``NutAssembly._check_success``).
- **Square D2** (``Square_D2``): the square nut x, y ∈ [-0.25, 0.25], yaw ∈ [0, 2π); the square
  peg x, y ∈ [-0.25, 0.25], yaw ∈ [0, π/2]; the round peg moved out of the scene (x = -10, y = 0),
  the round nut placed off the table (y ∈ [-1.1, -1.0]) and then cleared (robosuite's single-object
  mode 2); nut placements are redrawn (up to 5000 times) until the nut's horizontal radius does
  not overlap either peg's; the full-table ``agentview_full`` camera is added (MimicGen swaps it
  with ``agentview``; here the D1/D2 camera set uses it in place of ``agentview``).
  Success: the square nut on the square peg (``NutAssemblySquare``).

MimicGen draws the square peg's pose from NumPy's global generator when the model is built (one
pose per hard reset). Here the env is built once (``hard_reset=False``, see
:func:`equiform.sim.tasks.make_robosuite_env`) and the peg is moved at every reset, drawn from the
reset's seeded ``env.rng`` in MimicGen's order (x, y, yaw); the peg pose is written into the
model, so :meth:`~equiform.sim.env.SimEnv.model_xml` records it (robomimic's ``model_file``)
and :meth:`~equiform.sim.env.SimEnv.apply_model_file` restores it when a file is replayed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from robosuite.environments.manipulation.nut_assembly import (
    NutAssembly,
    NutAssemblySquare,
)
from robosuite.models.objects import MujocoObject
from robosuite.utils import RandomizationError
from robosuite.utils.placement_samplers import (
    SequentialCompositeSampler,
    UniformRandomSampler,
)

from equiform.sim.mimicgen_camera import add_agentview_full

NUT_TABLE_TOP = (0.0, 0.0, 0.82)  # robosuite NutAssembly's table_offset; MimicGen's placement reference
TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class PlacementRange:
    """Uniform placement ranges relative to :data:`NUT_TABLE_TOP`: x, y (m), yaw (rad)."""

    x: tuple[float, float]
    y: tuple[float, float]
    yaw: tuple[float, float] = (0.0, TWO_PI)

    def contains(self, x: float, y: float, tol: float = 1e-9) -> bool:
        return self.x[0] - tol <= x <= self.x[1] + tol and self.y[0] - tol <= y <= self.y[1] + tol


# MimicGen NutAssembly_D0._get_initial_placement_bounds (= robosuite NutAssembly's default sampler)
NUT_ASSEMBLY_D0_BOUNDS = {
    "SquareNut": PlacementRange((-0.115, -0.11), (0.11, 0.225)),
    "RoundNut": PlacementRange((-0.115, -0.11), (-0.225, -0.11)),
}
# MimicGen Square_D2._get_initial_placement_bounds; the round nut's far y range is Square_D0's
SQUARE_D2_NUT = PlacementRange((-0.25, 0.25), (-0.25, 0.25))
SQUARE_D2_PEG = PlacementRange((-0.25, 0.25), (-0.25, 0.25), (0.0, np.pi / 2))
SQUARE_D2_ROUND_NUT_FAR_Y = (-1.1, -1.0)
OFF_SCENE_PEG_XY = (-10.0, 0.0)  # where Square D1/D2 put the unused round peg
PEG_KEEPOUT_TRIES = 5000  # MimicGen Square_D1._reset_internal's retries

# robosuite model geometry the experts and progress stages use (PegsArena, square-nut.xml, round-nut.xml)
PEG_HALF_HEIGHT = 0.1  # both pegs: box / cylinder half-length along z, centre 0.03 m above the table
PEG_CENTRE_ABOVE_TABLE = 0.03
NUT_HALF_HEIGHT = 0.01
LIFT_MARGIN = 0.04  # robosuite's lift test (the stack tasks' too): centre this far above the table top
ON_PEG_XY = 0.03  # robosuite NutAssembly.on_peg: |dx|, |dy| below this ...
ON_PEG_HEIGHT = 0.05  # ... and the nut centre below table + this


def _uniform_sampler(name: str, bounds: PlacementRange) -> UniformRandomSampler:
    return UniformRandomSampler(
        name=name,
        x_range=list(bounds.x),
        y_range=list(bounds.y),
        rotation=bounds.yaw,
        rotation_axis="z",
        ensure_object_boundary_in_range=False,
        ensure_valid_placement=True,
        reference_pos=np.array(NUT_TABLE_TOP),
        z_offset=0.02,
    )


def _nut_sampler(bounds: dict[str, PlacementRange]) -> SequentialCompositeSampler:
    """One sub-sampler per nut, named as robosuite's NutAssembly expects (``<Nut>Sampler``)."""
    sampler = SequentialCompositeSampler(name="ObjectSampler")
    for nut, b in bounds.items():
        sampler.append_sampler(_uniform_sampler(f"{nut}Sampler", b))
    return sampler


def _yaw_quat_wxyz(angle: float) -> np.ndarray:
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


class _NutTaskMixin:
    """Progress stages and observed bodies shared by the nut tasks (robosuite ``NutAssembly`` subclasses)."""

    #: bodies without joints whose poses the observation carries after the objects' (the pegs)
    fixture_bodies: tuple[str, ...] = ("peg1", "peg2")

    def _body(self, name: str) -> np.ndarray:
        return np.asarray(self.sim.data.body_xpos[self.sim.model.body_name2id(name)])

    def nut_progress(self, nut_index: int) -> dict[str, bool]:
        """The stages of putting nut ``nut_index`` (0 square, 1 round) on its peg, now:

        - ``grasped``: both finger pads touch the nut (robosuite ``_check_grasp``);
        - ``lifted``: grasped and its centre more than 4 cm above the table top (robosuite's lift
          test; grasped too, because robosuite drops the nuts from 7 cm at reset);
        - ``above_peg``: its centre is within robosuite's on-peg tolerance (3 cm in x and y) of its
          peg's axis and its bottom face is above the peg's top (it can be lowered on);
        - ``on_peg``: robosuite's per-nut success (around its peg, low, the gripper away).
        """
        env: Any = self
        nut = env.nuts[nut_index]
        pos = np.asarray(env.sim.data.body_xpos[env.obj_body_id[nut.name]])
        peg = self._body(("peg1", "peg2")[nut_index])
        table = env.table_offset[2]
        near_axis = bool(np.all(np.abs(pos[:2] - peg[:2]) < ON_PEG_XY))
        dist = min(np.linalg.norm(env.sim.data.site_xpos[env.robots[0].eef_site_id[arm]] - pos) for arm in env.robots[0].arms)
        gripper_away = 1.0 - np.tanh(10.0 * dist) < 0.6  # robosuite NutAssembly._check_success's reach test
        grasped = bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=nut))
        return {
            "grasped": grasped,
            "lifted": grasped and bool(pos[2] > table + LIFT_MARGIN),
            "above_peg": near_axis and bool(pos[2] - NUT_HALF_HEIGHT > peg[2] + PEG_HALF_HEIGHT),
            "on_peg": bool(env.on_peg(pos, nut_index) and gripper_away),
        }


class NutAssemblyMG(_NutTaskMixin, NutAssembly):
    """MimicGen Nut Assembly D0: the square and the round nut, each onto its own fixed peg."""

    def __init__(self, **kwargs: Any) -> None:
        if "placement_initializer" in kwargs:
            raise TypeError("NutAssemblyMG defines its own placement_initializer (MimicGen's D0 bounds)")
        super().__init__(placement_initializer=_nut_sampler(NUT_ASSEMBLY_D0_BOUNDS), **kwargs)

    @property
    def task_objects(self) -> list[MujocoObject]:
        return list(self.nuts)

    progress_stages = ("square_grasped", "square_lifted", "square_above_peg", "square_on_peg",
                       "round_grasped", "round_lifted", "round_above_peg", "round_on_peg")

    def progress(self) -> dict[str, bool]:
        """The square nut's stages (see :meth:`nut_progress`) prefixed ``square_``, then the round nut's (``round_``)."""
        out: dict[str, bool] = {}
        for i, prefix in enumerate(("square", "round")):
            out.update({f"{prefix}_{k}": v for k, v in self.nut_progress(i).items()})
        return out


class _PegKeepoutSampler(SequentialCompositeSampler):
    """Redraws the whole placement until no object overlaps a keep-out disc (MimicGen Square D1/D2:
    a nut's horizontal radius plus a peg's)."""

    def __init__(self, name: str) -> None:
        super().__init__(name=name)
        self.keepout: list[tuple[np.ndarray, float]] = []  # (xy centre, radius), set before each sample()

    def sample(self, fixtures: Any = None, reference: Any = None, on_top: bool = True) -> dict[str, Any]:
        for _ in range(PEG_KEEPOUT_TRIES):
            placed = super().sample(fixtures=fixtures, reference=reference, on_top=on_top)
            if all(np.linalg.norm(np.asarray(pos[:2]) - centre) > radius + obj.horizontal_radius
                   for pos, _, obj in placed.values() for centre, radius in self.keepout):
                return placed
        raise RandomizationError(f"no nut placement clear of the pegs in {PEG_KEEPOUT_TRIES} draws")


class SquareD2MG(_NutTaskMixin, NutAssemblySquare):
    """MimicGen Square D2: the square nut onto the square peg, both placed anywhere in ±0.25 m, the peg
    at a yaw in [0, π/2]; the round nut and peg are out of the scene."""

    fixture_bodies = ("peg1",)

    def __init__(self, **kwargs: Any) -> None:
        if "placement_initializer" in kwargs:
            raise TypeError("SquareD2MG defines its own placement_initializer (MimicGen's D2 bounds)")
        sampler = _PegKeepoutSampler(name="ObjectSampler")
        sampler.append_sampler(_uniform_sampler("SquareNutSampler", SQUARE_D2_NUT))
        sampler.append_sampler(_uniform_sampler("RoundNutSampler", PlacementRange(SQUARE_D2_NUT.x, SQUARE_D2_ROUND_NUT_FAR_Y,
                                                                                  SQUARE_D2_NUT.yaw)))
        super().__init__(placement_initializer=sampler, **kwargs)

    def _load_model(self) -> None:
        super()._load_model()
        add_agentview_full(self.model)

    @property
    def task_objects(self) -> list[MujocoObject]:
        return [self.nuts[0]]

    progress_stages = ("grasped", "lifted", "above_peg", "on_peg")

    def progress(self) -> dict[str, bool]:
        """The square nut: ``grasped``, ``lifted``, ``above_peg``, ``on_peg`` (see :meth:`nut_progress`)."""
        return self.nut_progress(0)

    def place_pegs(self, peg_xy: tuple[float, float], peg_yaw: float) -> None:
        """Put the square peg at ``peg_xy`` (world x, y) with yaw ``peg_yaw`` and the round peg out of the scene."""
        model = self.sim.model
        square, round_ = model.body_name2id("peg1"), model.body_name2id("peg2")
        model.body_pos[square][:2] = peg_xy
        model.body_quat[square] = _yaw_quat_wxyz(peg_yaw)
        model.body_pos[round_][:2] = OFF_SCENE_PEG_XY
        self.sim.forward()

    def _peg_keepout(self) -> list[tuple[np.ndarray, float]]:
        """MimicGen's keep-out discs: (xy, radius) of the square peg (its half-diagonal) and the round one (its radius)."""
        model, data = self.sim.model, self.sim.data
        out = []
        for name in ("peg1", "peg2"):
            body = model.body_name2id(name)
            size = model.geom_size[model.body_geomadr[body]]
            radius = float(np.linalg.norm(size[:2])) if name == "peg1" else float(size[0])
            out.append((np.array(data.body_xpos[body][:2]), radius))
        return out

    def _reset_internal(self) -> None:
        if not self.deterministic_reset:
            x = NUT_TABLE_TOP[0] + self.rng.uniform(*SQUARE_D2_PEG.x)
            y = NUT_TABLE_TOP[1] + self.rng.uniform(*SQUARE_D2_PEG.y)
            self.place_pegs((x, y), float(self.rng.uniform(*SQUARE_D2_PEG.yaw)))
            self.placement_initializer.keepout = self._peg_keepout()
        super()._reset_internal()  # NutAssembly: samples the nuts, clears the round one (single-object mode)
