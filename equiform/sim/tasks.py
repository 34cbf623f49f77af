"""MimicGen-style task variants on robosuite 1.5 base environments, and the task registry.

Placement bounds and the D1 camera change are MimicGen's published values (MimicGen's task configs): Stack D0
places both cubes in x, y ∈ [-0.08, 0.08] around the table centre, D1 in [-0.20, 0.20], any
yaw; D1 tasks add MimicGen's full-table ``agentview_full`` camera, which replaces ``agentview``
in the point-cloud camera set. Robot: Panda, composite BASIC controller with the arm's OSC_POSE
part switched to absolute world-frame goals (orientation in the grip-site frame), 20 Hz control.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from equiform.errors import MissingExtraError, UnknownTaskError
from equiform.sim.gl import configure_gl

configure_gl()  # before robosuite/mujoco are imported
# robosuite logs a page of warnings per import and env (missing private macros, optional robot
# packages, absent robot parts); a filter survives robosuite resetting its logger's level.
logging.getLogger("robosuite_logs").addFilter(lambda record: record.levelno >= logging.ERROR)

try:
    import robosuite  # noqa: E402
except ModuleNotFoundError as err:  # the core install: `equiform eval`, `data generate` ... say what to install
    raise MissingExtraError("sim", err.name, "simulation (robosuite tasks)") from err
from robosuite.environments.manipulation.lift import Lift  # noqa: E402
from robosuite.environments.manipulation.stack import Stack  # noqa: E402
from robosuite.models.arenas import TableArena  # noqa: E402
from robosuite.models.objects import BoxObject  # noqa: E402
from robosuite.models.tasks import ManipulationTask  # noqa: E402
from robosuite.utils.mjcf_utils import CustomMaterial  # noqa: E402
from robosuite.utils.placement_samplers import UniformRandomSampler  # noqa: E402

from equiform.sim.mimicgen_camera import AGENTVIEW_FULL, add_agentview_full  # noqa: E402
from equiform.sim.nut_tasks import NutAssemblyMG, SquareD2MG  # noqa: E402
from equiform.sim.pointcloud import DEFAULT_CAMERAS  # noqa: E402  (imports mujoco: after configure_gl)
from equiform.sim.two_arm import CAMERAS_TWO_ARM, TwoArmHandoverBlock, TwoArmLiftTW  # noqa: E402

TABLE_TOP = (0.0, 0.0, 0.8)  # robosuite's table_offset for these tasks
CONTROL_FREQ = 20
CONSTRUCTION_SEED = 0  # seeds the model-building draws of every env (see make_robosuite_env)
CAMERAS_D0 = DEFAULT_CAMERAS  # robosuite's views plus the wrist camera
CAMERAS_D1 = tuple(AGENTVIEW_FULL if c == "agentview" else c for c in CAMERAS_D0)  # MimicGen's full-table view


def _sampler(half_range: float) -> UniformRandomSampler:
    """Uniform x, y in ±half_range around the table centre, yaw in [0, 2π) (rotation=None)."""
    return UniformRandomSampler(
        name="ObjectSampler",
        x_range=[-half_range, half_range],
        y_range=[-half_range, half_range],
        rotation=None,
        ensure_object_boundary_in_range=False,
        ensure_valid_placement=True,
        reference_pos=np.array(TABLE_TOP),
        z_offset=0.01,
    )


LIFT_MARGIN = 0.04  # robosuite's own "lifted" test: object centre this far above the table top (m)


def _body_pos(env: Any, obj: BoxObject) -> np.ndarray:
    return np.asarray(env.sim.data.body_xpos[env.sim.model.body_name2id(obj.root_body)])


def _half_size(obj: BoxObject) -> float:
    return float(np.max(obj.size))  # BoxObject.size holds the half extents (cubes: all equal)


def pick_place_progress(env: Any, pick: BoxObject, place: BoxObject | None) -> dict[str, bool]:
    """The stages of picking ``pick`` (and placing it on ``place``) in the current sim state.

    - ``grasped``: both finger pads touch ``pick`` (robosuite's ``_check_grasp``);
    - ``lifted``: its centre is more than 4 cm above the table top (robosuite's Lift success test);
    - ``above_target`` (with ``place``): its centre is horizontally within ``place``'s half-size of
      ``place``'s centre and its bottom face is above ``place``'s top face (it can be lowered on);
    - ``stacked`` (with ``place``): lifted, released and touching ``place`` (robosuite's Stack success).
    """
    pos = _body_pos(env, pick)
    grasped = bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=pick))
    lifted = bool(pos[2] > env.table_offset[2] + LIFT_MARGIN)
    out = {"grasped": grasped, "lifted": lifted}
    if place is not None:
        target = _body_pos(env, place)
        over = float(np.linalg.norm(pos[:2] - target[:2])) < _half_size(place)
        higher = pos[2] - _half_size(pick) > target[2] + _half_size(place) - 1e-3  # 1 mm contact tolerance
        out["above_target"] = bool(over and higher)
        out["stacked"] = bool(lifted and not grasped and env.check_contact(pick, place))
    return out


class StackMG(Stack):
    """robosuite Stack with MimicGen placement bounds (and the D1 camera)."""

    def __init__(self, half_range: float = 0.08, full_camera: bool = False, **kwargs: Any) -> None:
        self._full_camera = full_camera
        super().__init__(placement_initializer=_sampler(half_range), **kwargs)

    def _load_model(self) -> None:
        super()._load_model()
        if self._full_camera:
            add_agentview_full(self.model)

    @property
    def task_objects(self) -> list[BoxObject]:
        return [self.cubeA, self.cubeB]

    #: the names :meth:`progress` returns, in task order
    progress_stages = ("grasped", "lifted", "above_target", "stacked")

    def progress(self) -> dict[str, bool]:
        """Cube A on cube B: ``grasped``, ``lifted``, ``above_target``, ``stacked`` (now, not max)."""
        return pick_place_progress(self, self.cubeA, self.cubeB)


class StackThreeMG(Stack):
    """Three cubes: A (2 cm half-size) on B (2.5 cm), then C (2 cm) on A (MimicGen StackThree)."""

    def __init__(self, half_range: float = 0.10, full_camera: bool = False, **kwargs: Any) -> None:
        self._full_camera = full_camera
        super().__init__(placement_initializer=_sampler(half_range), **kwargs)

    def _load_model(self) -> None:
        # Stack._load_model builds two cubes; this is the same scene with a third one.
        super(Stack, self)._load_model()  # ManipulationEnv: loads the robots
        xpos = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])
        self.robots[0].robot_model.set_base_xpos(xpos)
        arena = TableArena(table_full_size=self.table_full_size, table_friction=self.table_friction, table_offset=self.table_offset)
        arena.set_origin([0, 0, 0])
        tex = {"type": "cube"}
        mat = {"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"}
        colours = {"cubeA": ("WoodRed", [1, 0, 0, 1], 0.02), "cubeB": ("WoodGreen", [0, 1, 0, 1], 0.025),
                   "cubeC": ("WoodBlue", [0, 0, 1, 1], 0.02)}
        cubes = []
        for name, (texture, rgba, half) in colours.items():
            material = CustomMaterial(texture=texture, tex_name=f"{name}_tex", mat_name=f"{name}_mat",
                                      tex_attrib=tex, mat_attrib=mat)
            cubes.append(BoxObject(name=name, size_min=[half] * 3, size_max=[half] * 3, rgba=rgba, material=material))
        self.cubeA, self.cubeB, self.cubeC = cubes
        self.placement_initializer.reset()
        self.placement_initializer.add_objects(cubes)
        self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots], mujoco_objects=cubes)
        if self._full_camera:
            add_agentview_full(self.model)

    def _setup_references(self) -> None:
        super()._setup_references()
        self.cubeC_body_id = self.sim.model.body_name2id(self.cubeC.root_body)

    @property
    def task_objects(self) -> list[BoxObject]:
        return [self.cubeA, self.cubeB, self.cubeC]

    progress_stages = ("grasped", "lifted", "above_target", "stacked",
                       "c_grasped", "c_lifted", "c_above_target", "c_stacked")

    def progress(self) -> dict[str, bool]:
        """A on B (``grasped`` ... ``stacked``), then C on A (the same stages prefixed ``c_``)."""
        first = pick_place_progress(self, self.cubeA, self.cubeB)
        second = pick_place_progress(self, self.cubeC, self.cubeA)
        return {**first, **{f"c_{k}": v for k, v in second.items()}}

    def _stacked(self, top: BoxObject, bottom: BoxObject) -> bool:
        lifted = self.sim.data.body_xpos[self.sim.model.body_name2id(top.root_body)][2] > self.table_offset[2] + 0.04
        grasped = self._check_grasp(gripper=self.robots[0].gripper, object_geoms=top)
        return bool(lifted and not grasped and self.check_contact(top, bottom))

    def _check_success(self) -> bool:
        return self._stacked(self.cubeA, self.cubeB) and self._stacked(self.cubeC, self.cubeA)

    def reward(self, action: Any = None) -> float:
        return float(self._check_success())


class LiftMG(Lift):
    """robosuite Lift (its own bounds, x, y ∈ ±0.03), for quick demos."""

    @property
    def task_objects(self) -> list[BoxObject]:
        return [self.cube]

    progress_stages = ("grasped", "lifted")

    def progress(self) -> dict[str, bool]:
        """The cube: ``grasped``, ``lifted`` (the task's success)."""
        return pick_place_progress(self, self.cube, None)


@dataclass(frozen=True)
class TaskSpec:
    """A registered task.

    Attributes:
        name: registry key (``stack_d1`` ...).
        env_class / env_kwargs: the robosuite environment and its extra constructor arguments.
        cameras: the point-cloud cameras.
        max_steps: evaluation horizon (the authors' released configuration).
        robomimic_names: env names used in robomimic/MimicGen HDF5 metadata for this task.
    """

    name: str
    env_class: type
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    cameras: tuple[str, ...] = CAMERAS_D0
    max_steps: int = 400
    robomimic_names: tuple[str, ...] = ()
    description: str = ""


TASKS: dict[str, TaskSpec] = {
    "stack_d0": TaskSpec("stack_d0", StackMG, {"half_range": 0.08}, CAMERAS_D0, 400, ("Stack_D0", "Stack"),
                         "stack cube A on cube B, x, y in ±0.08 m"),
    "stack_d1": TaskSpec("stack_d1", StackMG, {"half_range": 0.20, "full_camera": True}, CAMERAS_D1, 400,
                         ("Stack_D1",), "stack cube A on cube B, x, y in ±0.20 m"),
    "stack_three_d1": TaskSpec("stack_three_d1", StackThreeMG, {"half_range": 0.20, "full_camera": True}, CAMERAS_D1,
                               400, ("StackThree_D1",), "stack A on B, then C on A, x, y in ±0.20 m"),
    "lift": TaskSpec("lift", LiftMG, {}, CAMERAS_D0, 200, ("Lift",), "lift the cube (quick demo task)"),
    "nut_assembly_d0": TaskSpec("nut_assembly_d0", NutAssemblyMG, {}, CAMERAS_D0, 500, ("NutAssembly_D0", "NutAssembly"),
                                "square nut onto the square peg, round nut onto the round peg (MimicGen D0)"),
    "square_d2": TaskSpec("square_d2", SquareD2MG, {}, CAMERAS_D1, 400, ("Square_D2",),
                          "square nut onto the square peg, nut and peg in ±0.25 m, peg yaw in [0, 90°]"),
    # two Pandas side by side (robosuite "parallel"), RoboTwin-like cameras and the robotwin store layout
    "two_arm_lift": TaskSpec("two_arm_lift", TwoArmLiftTW, {"robots": ["Panda", "Panda"], "env_configuration": "parallel"},
                             CAMERAS_TWO_ARM, 300, (), "two arms lift a pot by its two handles"),
    "two_arm_handover": TaskSpec("two_arm_handover", TwoArmHandoverBlock,
                                 {"robots": ["Panda", "Panda"], "env_configuration": "parallel"}, CAMERAS_TWO_ARM, 400, (),
                                 "the left arm hands a block to the right arm"),
}


def get_task(name: str) -> TaskSpec:
    """The registered task ``name``; an unknown name lists the known ones."""
    if name not in TASKS:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}")
    return TASKS[name]


def progress(env: Any) -> dict[str, bool]:
    """The named task stages reached in the current state of ``env`` (a :class:`~equiform.sim.env.SimEnv`
    or the raw robosuite env of a registered task), each a bool: stack ``grasped``, ``lifted``,
    ``above_target``, ``stacked``; lift ``grasped``, ``lifted``; nuts ``grasped``, ``lifted``,
    ``above_peg``, ``on_peg`` (per nut, prefixed ``square_`` / ``round_`` in nut assembly). An evaluation records, per episode,
    the maximum (logical or) over its steps."""
    raw = getattr(env, "env", env)
    if not hasattr(raw, "progress"):
        raise TypeError(f"{type(raw).__name__} is not a registered task environment (no progress())")
    return raw.progress()


def progress_stages(task: str) -> tuple[str, ...]:
    """The stage names :func:`progress` reports for ``task``, in task order."""
    return tuple(get_task(task).env_class.progress_stages)


def task_from_robomimic_name(env_name: str) -> TaskSpec:
    """The task whose robomimic/MimicGen env name is ``env_name`` (e.g. ``Stack_D1``)."""
    for spec in TASKS.values():
        if env_name in spec.robomimic_names:
            return spec
    known = sorted(n for spec in TASKS.values() for n in spec.robomimic_names)
    raise UnknownTaskError(f"no task for robomimic env name {env_name!r}; supported: {', '.join(known)}")


def controller_config(absolute: bool = True) -> dict[str, Any]:
    """Panda composite BASIC controller; the arm's OSC_POSE takes absolute world-frame goals."""
    cfg = robosuite.load_composite_controller_config(controller="BASIC", robot="Panda")
    arm = cfg["body_parts"]["right"]
    if arm.get("type") != "OSC_POSE":
        raise RuntimeError(f"robosuite BASIC Panda config: expected arm controller OSC_POSE, got {arm.get('type')!r}")
    if absolute:
        arm["input_type"] = "absolute"
        arm["input_ref_frame"] = "world"
    # The other parts of the BASIC config do not exist on a Panda (robosuite warns and drops them).
    cfg["body_parts"] = {"right": arm}
    return cfg


def make_robosuite_env(spec: TaskSpec, absolute: bool = True, camera_obs: bool = False, **overrides: Any) -> Any:
    """The raw robosuite environment for ``spec``.

    ``hard_reset=False`` keeps one compiled model for the whole life of the env, so renderers bound
    to it stay valid across resets (and resets are ~10× faster).

    ``seed=CONSTRUCTION_SEED``: robosuite draws parts of the *model* from ``env.rng`` when the env
    is built, e.g. Lift's cube half-size uniform in [0.020, 0.022] m, and an unseeded env draws them
    from OS entropy. Two processes (run to run, or generation workers) then simulated different
    cubes: the same reset seed gave cube heights 0.25 mm apart and trajectories that drifted to
    episode lengths 56 vs 57. A fixed construction seed makes every env of a task the same model;
    per-episode randomness comes only from :meth:`SimEnv.reset`'s seed.
    """
    kwargs: dict[str, Any] = dict(
        seed=CONSTRUCTION_SEED,
        robots="Panda",
        controller_configs=controller_config(absolute),
        has_renderer=False,
        has_offscreen_renderer=camera_obs,
        use_camera_obs=camera_obs,
        use_object_obs=False,
        control_freq=CONTROL_FREQ,
        ignore_done=True,
        hard_reset=False,
        horizon=100_000,
        reward_shaping=False,
    )
    kwargs.update(spec.env_kwargs)
    kwargs.update(overrides)
    return spec.env_class(**kwargs)
