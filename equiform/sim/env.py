"""``SimEnv``: one task environment with seeded resets and point-cloud observations.

Observation dict (numpy, world frame, metres), single-arm tasks (the ``mimicgen`` schema)::

    robot0_eef_pos       (3,)     grip-site position
    robot0_eef_quat      (4,)     grip-site orientation, quaternion xyzw
    robot0_gripper_qpos  (2,)     finger joint positions
    point_cloud          (N, 3|6) xyz (+ rgb in 0..1), only with ``point_cloud=True``
    object_pos           (K, 3)   task object positions (privileged; not stored in datasets), then
                                  the task's fixed bodies (``fixture_bodies``: the nut tasks' pegs)
    object_rot           (K, 3, 3) their orientations

Two-arm tasks (:mod:`equiform.sim.two_arm`, the ``robotwin`` layout) replace the robot keys by
``left_endpose``/``right_endpose`` ``(7,)`` (grip-site position + quaternion wxyz) and
``left_gripper``/``right_gripper`` ``(1,)`` (opening in [0, 1]); the task's
:class:`~equiform.sim.arms.ArmLayout` says which (``SimEnv.arms``).

Why the *site* orientation for ``robot0_eef_quat``: robosuite 1.5's observable of that name is
the hand *body* orientation (inconsistent with the site position, robosuite issue #298), while
absolute OSC goals are grip-site orientations; storing the site frame keeps state and action in
one frame. Actions: ``(10,)`` per arm ``[pos, rot6d, gripper]`` absolute (see :mod:`equiform.sim.actions`).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from equiform.sim.actions import CLOUD_KEY
from equiform.sim.arms import ArmLayout, layout_of
from equiform.sim.cloud_backends import check_cloud_backend
from equiform.sim.gl import gl_error
from equiform.sim.pointcloud import (
    PointCloudSource,
    WorkspaceBox,
    make_point_cloud,
)
from equiform.sim.tasks import TaskSpec, get_task, make_robosuite_env

Observation = dict[str, np.ndarray]


def _yaw_quat_wxyz(angle: float) -> np.ndarray:
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def _quat_mul_wxyz(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


class SimEnv:
    """A registered task with MimicGen-style observations.

    Args:
        task: task name or spec.
        point_cloud: render the 4-camera point cloud into every observation.
        num_points, image_size, rgb: point-cloud settings (the authors' settings: 1024, 84, xyz (+rgb)).
        layout_yaw: ``(lo, hi)`` degrees: after the seeded placement, rotate the whole object layout
            about the table centre by a yaw uniform in [lo, hi] (evaluation outside the training
            placement range); ``None`` = the task's own placement.
        camera_obs: also let robosuite render its own camera observations (benchmark baseline only).
        cloud_backend: how the cloud's depth is found (:mod:`equiform.sim.pointcloud`): ``"render"``
            (GL depth images; the default of this class) or ``"raycast"`` (CPU rays against the
            collision geoms, no GL; several times faster with software GL; what ``data generate``
            and ``equiform eval`` use unless ``--cloud-backend render``).
    """

    def __init__(
        self,
        task: str | TaskSpec,
        point_cloud: bool = True,
        num_points: int = 1024,
        image_size: int = 84,
        rgb: bool = False,
        layout_yaw: tuple[float, float] | None = None,
        camera_obs: bool = False,
        cloud_backend: str = "render",
    ) -> None:
        check_cloud_backend(cloud_backend)  # before the (slow) robosuite env is built
        self.spec = get_task(task) if isinstance(task, str) else task
        overrides: dict[str, Any] = {}
        if camera_obs:
            overrides = dict(camera_names=list(self.spec.cameras), camera_heights=image_size,
                             camera_widths=image_size, camera_depths=True)
        self.env = make_robosuite_env(self.spec, absolute=True, camera_obs=camera_obs, **overrides)
        self.layout_yaw = layout_yaw
        self.objects = list(self.env.task_objects)
        # bodies without joints that the task moves at reset or that the expert plans with (pegs)
        self.fixtures = list(getattr(self.env, "fixture_bodies", ()))
        self.object_names = [o.name for o in self.objects] + self.fixtures
        sim = self.env.sim
        self._object_body_ids = [sim.model.body_name2id(o.root_body) for o in self.objects]
        self._object_body_ids += [sim.model.body_name2id(name) for name in self.fixtures]
        # the fixtures' built poses, restored at every reset (a layout rotation moves them in the model)
        self._fixture_home = {name: (np.array(sim.model.body_pos[i]), np.array(sim.model.body_quat[i]))
                              for name, i in zip(self.fixtures, self._object_body_ids[len(self.objects):])}
        self.table_top = tuple(float(v) for v in self.env.table_offset)  # 0.8 m (stack, lift), 0.82 m (nut tasks)
        self.arms: ArmLayout = layout_of(self.spec.env_class)
        robots = [self.env.robots[r] for r in self.arms.robots]  # in the schema's arm order
        self._site_ids = [robot.eef_site_id["right"] for robot in robots]
        self._finger_qpos_idx = [list(robot._ref_gripper_joint_pos_indexes["right"]) for robot in robots]
        finger_ranges = [sim.model.jnt_range[[sim.model.joint_name2id(j) for j in robot.gripper["right"].joints]]
                         for robot in robots]
        self._finger_low = [r[:, 0].copy() for r in finger_ranges]
        self._finger_high = [r[:, 1].copy() for r in finger_ranges]
        self.cloud: PointCloudSource | None = None
        if point_cloud:
            self.cloud = make_point_cloud(
                cloud_backend, sim.model._model, self.spec.cameras, WorkspaceBox.above_table(self.table_top), image_size,
                num_points, rgb,
            )
        self.steps = 0

    @property
    def max_steps(self) -> int:
        return self.spec.max_steps

    # -- control --------------------------------------------------------------------------------
    def reset(self, seed: int) -> Observation:
        """Reset to the initial state determined by ``seed`` (robot joint noise and placement)."""
        rng = np.random.default_rng(seed)
        model = self.env.sim.model
        for name, (pos, quat) in self._fixture_home.items():
            model.body_pos[model.body_name2id(name)] = pos
            model.body_quat[model.body_name2id(name)] = quat
        # robosuite draws robot init noise from env.rng and placements from the sampler's rng
        self.env.rng = rng
        sampler = self.env.placement_initializer
        sampler.rng = rng
        for sub in getattr(sampler, "samplers", {}).values():  # a SequentialCompositeSampler's parts draw from their own
            sub.rng = rng
        self.env.reset()
        if self.layout_yaw is not None:
            self._rotate_layout(float(np.deg2rad(rng.uniform(*self.layout_yaw))))
        self.steps = 0
        return self.observe()

    def _rotate_layout(self, angle: float) -> None:
        """Rigidly rotate all object placements and fixtures about the vertical axis through the table
        centre (pairwise distances are kept, so no new collisions)."""
        c, s = np.cos(angle), np.sin(angle)
        centre = np.asarray(self.table_top[:2])
        q_yaw = _yaw_quat_wxyz(angle)
        for obj in self.objects:
            joint = obj.joints[0]
            qpos = np.array(self.env.sim.data.get_joint_qpos(joint))
            xy = qpos[:2] - centre
            qpos[:2] = centre + np.array([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]])
            qpos[3:7] = _quat_mul_wxyz(q_yaw, qpos[3:7])
            self.env.sim.data.set_joint_qpos(joint, qpos)
        model = self.env.sim.model
        for name in self.fixtures:
            body = model.body_name2id(name)
            xy = model.body_pos[body][:2] - centre
            model.body_pos[body][:2] = centre + np.array([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]])
            model.body_quat[body] = _quat_mul_wxyz(q_yaw, model.body_quat[body])
        self.env.sim.forward()

    def step(self, action: np.ndarray, with_cloud: bool = True) -> Observation:
        """Execute one absolute pose action (``(10,)`` per arm) for one control period (1/20 s).
        ``with_cloud=False`` leaves the point cloud out of the returned observation (a rollout skips
        the clouds its policy will not read: they are most of a step's cost)."""
        self.env.step(self.arms.osc_command(action))
        self.steps += 1
        return self.observe(with_cloud)

    def success(self) -> bool:
        return bool(self.env._check_success())

    # -- observation ----------------------------------------------------------------------------
    def eef_pose(self, arm: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Grip-site position ``(3,)`` and rotation ``(3, 3)`` of schema arm ``arm``."""
        data, site = self.env.sim.data, self._site_ids[arm]
        return np.array(data.site_xpos[site]), np.array(data.site_xmat[site]).reshape(3, 3)

    def observe(self, with_cloud: bool = True) -> Observation:
        data = self.env.sim.data
        grippers = [self.arms.gripper_state(np.array(data.qpos[idx]), low, high)
                    for idx, low, high in zip(self._finger_qpos_idx, self._finger_low, self._finger_high)]
        obs: Observation = {
            **self.arms.observation([self.eef_pose(i) for i in range(self.arms.num_arms)], grippers),
            "object_pos": np.stack([np.array(data.body_xpos[i]) for i in self._object_body_ids]),
            "object_rot": np.stack([np.array(data.body_xmat[i]).reshape(3, 3) for i in self._object_body_ids]),
        }
        if self.cloud is not None and with_cloud:
            obs[CLOUD_KEY] = self.cloud(data._data)
        return obs

    def render_rgb(self, camera: str | None = None, size: int = 256) -> np.ndarray:
        """``(size, size, 3)`` uint8 frame for videos (default camera: the env class's ``video_camera``,
        else the task's second camera, agentview)."""
        import mujoco  # deferred: imports robosuite / MuJoCo (the sim extra)


        if getattr(self, "_video_renderer", None) is None:
            try:
                self._video_renderer = mujoco.Renderer(self.env.sim.model._model, size, size)
            except Exception as err:
                raise gl_error(err) from err
        self._video_renderer.update_scene(self.env.sim.data._data, camera=camera or getattr(self.env, "video_camera", self.spec.cameras[1]))
        return self._video_renderer.render().copy()

    # -- states (robomimic layout) ---------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Flattened MuJoCo state ``[time, qpos, qvel]`` (robomimic's ``states`` rows)."""
        return np.array(self.env.sim.get_state().flatten())

    def set_state(self, state: np.ndarray) -> None:
        self.env.sim.set_state_from_flattened(np.asarray(state))
        self.env.sim.forward()

    def model_xml(self) -> str:
        """The MJCF of the current model (robomimic's per-demo ``model_file``), fixture poses included."""
        return self.env.sim.model.get_xml()

    def apply_model_file(self, xml: str) -> None:
        """Give the fixtures (e.g. Square D2's peg) the poses a recorded ``model_file`` has for them;
        the rest of a demo's initial state is in its ``states``. Nothing to do for a task without fixtures.

        Raises:
            ValueError: the XML has no ``<body name=...>`` for a fixture.
        """
        if not self.fixtures:
            return

        root = ET.fromstring(xml)
        model = self.env.sim.model
        for name in self.fixtures:
            body = root.find(f".//body[@name='{name}']")
            if body is None:
                raise ValueError(f"model_file has no <body name={name!r}> (task {self.spec.name!r} needs its pose)")
            model.body_pos[model.body_name2id(name)] = np.array(body.get("pos", "0 0 0").split(), dtype=float)
            model.body_quat[model.body_name2id(name)] = np.array(body.get("quat", "1 0 0 0").split(), dtype=float)
        self.env.sim.forward()

    def close(self) -> None:
        if self.cloud is not None:
            self.cloud.close()
        if getattr(self, "_video_renderer", None) is not None:
            self._video_renderer.close()
            self._video_renderer = None
        self.env.close()
