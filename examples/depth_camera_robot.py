"""A robot program that drives a served EquiForm policy from calibrated depth cameras.

The "robot" is the simulator, seen the way a real one is: each control cycle reads one depth image
per camera and the camera's calibration (intrinsics ``K`` and the camera-to-world pose; the
wrist camera's pose changes as the arm moves), turns them into the policy's cloud with
:func:`equiform.serve.camera.cloud_from_depth`, reads the end-effector pose and gripper, and asks
``equiform serve`` for the next action chunk with :class:`equiform.serve.client.PolicyClient`.
Nothing here imports the policy: a real robot swaps the simulated depth images for its camera
driver's and ``env.step`` for its arm controller.

    equiform serve --checkpoint zoo:stack_d1/full-robust --port 8765 &
    python examples/depth_camera_robot.py --server 127.0.0.1:8765 --task stack_d1 --episodes 10

Episode ``i`` starts from the evaluation initial state ``100000 + i`` and resets the server's
sampler with ``(seed, i)``, as ``equiform eval --episodes N --seed S`` does, so the successes can be
compared with the in-process evaluation of the same entry. Needs the ``sim`` and ``serve`` extras.
"""

from __future__ import annotations

import argparse
import collections
import time

import numpy as np
import torch

from equiform.errors import UserInputError
from equiform.geometry.clouds import WorkspaceBox
from equiform.model.processor import action_from_raw
from equiform.model.schema import get_schema
from equiform.serve.camera import CloudSpec, DepthCamera, cloud_from_depth
from equiform.serve.client import PolicyClient
from equiform.sim.env import SimEnv
from equiform.sim.generate import EVAL_SEED_BASE
from equiform.sim.pointcloud import RayCastPointCloud, opencv_calibration


class SimulatedDepthCameras:
    """The task's cameras as depth sensors: ``read()`` → depth images (metres; 0 where a pixel sees
    nothing, as a RealSense reports it) and their calibrations at this instant."""

    def __init__(self, env: SimEnv, size: int = 84) -> None:
        self.model, self.data = env.env.sim.model._model, env.env.sim.data._data
        self.sensor = RayCastPointCloud(self.model, env.spec.cameras, size=size)

    def read(self) -> tuple[list[np.ndarray], list[DepthCamera]]:
        depths = [np.where(np.isfinite(d), d, 0.0) for d in self.sensor.depth_images(self.data)]
        cameras = [DepthCamera(*opencv_calibration(self.model, self.data, cid, self.sensor.size), depth_units="m", name=name)
                   for name, cid in zip(self.sensor.cameras, self.sensor.camera_ids)]
        return depths, cameras

    def close(self) -> None:
        self.sensor.close()


def cloud_spec(info: dict, env: SimEnv) -> CloudSpec:
    """What the served policy was trained on: the checkpoint's record, else the simulator's crop
    (policies trained before checkpoints recorded their clouds: 1,024 points in the box above the table)."""
    try:
        return CloudSpec.from_record(info.get("observed_cloud"), f"served policy {info.get('name')!r}")
    except UserInputError:
        return CloudSpec(WorkspaceBox.above_table(env.table_top), 1024)


def run(server: str, task: str, episodes: int, seed: int = 0, max_steps: int | None = None, token: str | None = None) -> dict:
    client = PolicyClient(f"ws://{server}", token=token)
    info = client.info()
    schema, n_obs = get_schema(info["schema"]), int(info["n_obs_steps"])
    env = SimEnv(task, point_cloud=False)
    cameras = SimulatedDepthCameras(env)
    spec = cloud_spec(info, env)
    cloud_ms, request_ms, results = [], [], []

    def observe(state: dict) -> dict:
        """The robot's observation now: the cameras' cloud and the arm's state keys."""
        start = time.perf_counter()
        depths, calibrated = cameras.read()
        cloud = cloud_from_depth(depths, calibrated, spec)
        cloud_ms.append((time.perf_counter() - start) * 1e3)
        return {**{k: state[k] for k in schema.observation_keys() if k != schema.point_cloud.key}, schema.point_cloud.key: cloud}

    try:
        for i in range(episodes):
            state = env.reset(EVAL_SEED_BASE + i)
            client.reset(seed, i)
            history = collections.deque([observe(state)] * n_obs, maxlen=n_obs)
            steps, success, limit = 0, False, max_steps or env.max_steps
            while steps < limit and not success:
                obs = {k: np.stack([h[k] for h in history]).astype(np.float32) for k in history[-1]}
                start = time.perf_counter()
                chunk = client.act(obs)  # the executed steps, in the training store's action convention
                request_ms.append((time.perf_counter() - start) * 1e3)
                for action in action_from_raw(schema, chunk, dtype=torch.float64).numpy():
                    history.append(observe(env.step(action)))
                    steps += 1
                    success = env.success()
                    if success or steps >= limit:
                        break
            results.append({"seed": EVAL_SEED_BASE + i, "success": success, "steps": steps})
            print(f"episode {i} (seed {EVAL_SEED_BASE + i}): {'success' if success else 'failure'} after {steps} steps", flush=True)
    finally:
        cameras.close()
        env.close()
        client.close()
    summary = {
        "policy": info.get("name"), "task": task, "episodes": episodes, "successes": sum(r["success"] for r in results),
        "cloud": {"num_points": spec.num_points, "box": spec.box.as_attribute()},
        "depth_to_cloud_ms_median": float(np.median(cloud_ms)), "request_ms_median": float(np.median(request_ms)),
        "request_ms_p99": float(np.percentile(request_ms, 99)), "results": results,
    }
    print(f"{summary['successes']}/{episodes} successes; depth -> cloud {summary['depth_to_cloud_ms_median']:.1f} ms, "
          f"request {summary['request_ms_median']:.0f} ms (median), {summary['request_ms_p99']:.0f} ms (p99)")
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--server", default="127.0.0.1:8765", help="HOST:PORT of `equiform serve`")
    parser.add_argument("--task", default="stack_d1")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0, help="the sampler seed (as `equiform eval --seed`)")
    parser.add_argument("--max-steps", type=int, default=None, help="per episode (default: the task's)")
    parser.add_argument("--token", default=None, help="the server's shared token, if it requires one")
    ns = parser.parse_args()
    run(ns.server, ns.task, ns.episodes, ns.seed, ns.max_steps, ns.token)


if __name__ == "__main__":
    main()
