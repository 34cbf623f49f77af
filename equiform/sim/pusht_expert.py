"""A Push-T expert: sampling-based push planning with gym_pusht's simulator as its model.

The block moves only while the pusher touches it (no friction with the ground, but the kinematic
pusher stops it when it stops: measured velocity ~1e-7 units/s one step after), so the task is a
sequence of pushes. At each decision the expert:

1. rebuilds the scene in its own gym_pusht model from the observation (block pose fitted to the
   eight keypoints, pusher position; velocities zero, as the block is at rest between pushes);
2. scores candidate pushes: contact points along the T's eight edges (one per ~30 units), pushing
   along the inward normal and +-0.5 rad (finer stages: five angles), each simulated in the model
   from a pre-contact point; the cost is the mean squared distance of the block's keypoints to the
   goal's (units^2); the best prefix of each push counts;
3. drives the pusher to the pre-contact point of the best push along a collision-free path (a
   visibility graph over the corners of the block grown by the pusher radius), waits until it
   settles, re-simulates the push from the state actually reached and executes its best prefix.

Push lengths and speeds shrink as the cost falls (coarse 90 units at 18 units/step, then 40 at 10,
then 16 at 4), which is what reaches the 95 % coverage gym_pusht calls success.
Positions inside are gym_pusht workspace units; :meth:`PushTExpert.act` reads and returns metres.
"""

from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from equiform.sim.pusht import (
    AGENT_KEY,
    CLOUD_KEY,
    import_gym_pusht,
    to_metres,
    to_units,
)

AGENT_RADIUS = 15.0  # gym_pusht's pusher (PushTEnv.add_circle radius), units
WORKSPACE = (22.0, 490.0)  # pre-contact points and waypoints stay this far inside the walls (5..506)
T_OUTLINE = ((-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30))  # local, units


@dataclass(frozen=True)
class Stage:
    gap: float  # pre-contact distance between pusher and edge (units)
    dist: float  # push length beyond the gap (units)
    speed: float  # target advance per control step (units)
    angles: tuple[float, ...]  # push directions about the inward normal (rad)
    above: float  # used while the cost is above this (units^2)


STAGES = (
    Stage(10.0, 90.0, 18.0, (-0.5, 0.0, 0.5), 1500.0),
    Stage(8.0, 40.0, 10.0, (-0.5, 0.0, 0.5), 150.0),
    Stage(6.0, 16.0, 4.0, (-0.6, -0.3, 0.0, 0.3, 0.6), 0.0),
)


@dataclass
class Segment:
    """Hold the pusher target ``target`` until the pusher is within ``tol`` units (and moved less
    than 1 unit in the last step when ``settle``), for at most ``steps`` control steps."""

    target: np.ndarray
    tol: float
    steps: int
    settle: bool = False


def _edges() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The T outline's edges ``(a, b, outward normal)`` in the block's local frame."""
    from shapely.geometry import (  # deferred: optional dependency of the pusht extra
        Point,
        Polygon,
    )

    poly = Polygon(T_OUTLINE)
    out = []
    for i, a in enumerate(T_OUTLINE):
        a, b = np.array(a, float), np.array(T_OUTLINE[(i + 1) % len(T_OUTLINE)], float)
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([d[1], -d[0]])
        if poly.contains(Point(*((a + b) / 2 + 1e-3 * n))):
            n = -n
        out.append((a, b, n))
    return out


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


class PushTModel:
    """gym_pusht's simulator as the planner's model: set a state, roll pusher targets, read the cost."""

    def __init__(self) -> None:
        self.pusht = import_gym_pusht()
        self.env = self.pusht.PushTEnv(obs_type="state", render_mode="rgb_array")
        self.env.reset(seed=0)
        shapes = self.env._block_shapes
        self.local_keypoints = np.array([[v.x, v.y] for s in shapes for v in s.get_vertices()])  # (8, 2)
        goal = self.env.get_goal_pose_body(self.env.goal_pose)
        self.goal_keypoints = np.array([list(goal.local_to_world(tuple(v))) for v in self.local_keypoints])
        self.edges = _edges()

    # -- state ---------------------------------------------------------------------------------
    def fit_block(self, keypoints: np.ndarray) -> tuple[np.ndarray, float]:
        """Block body origin ``(2,)`` and angle from its eight keypoints ``(8, 2)`` (least squares, exact for exact keypoints)."""
        v, k = self.local_keypoints, np.asarray(keypoints, np.float64)
        vc, kc = v - v.mean(0), k - k.mean(0)
        angle = float(np.arctan2((vc[:, 0] * kc[:, 1] - vc[:, 1] * kc[:, 0]).sum(), (vc * kc).sum()))
        return k.mean(0) - _rotate(v.mean(0), angle), angle

    def set_state(self, agent: np.ndarray, block_pos: np.ndarray, block_angle: float) -> None:
        """Place pusher and block at rest (the angle first: pymunk turns a body about its centre of gravity)."""
        a, b = self.env.agent, self.env.block
        a.position, a.velocity = tuple(map(float, agent)), (0.0, 0.0)
        b.angle = float(block_angle)
        b.position = tuple(map(float, block_pos))
        b.velocity, b.angular_velocity = (0.0, 0.0), 0.0

    def save(self) -> tuple:
        a, b = self.env.agent, self.env.block
        return tuple(a.position), tuple(a.velocity), tuple(b.position), b.angle, tuple(b.velocity), b.angular_velocity

    def restore(self, s: tuple) -> None:
        a, b = self.env.agent, self.env.block
        a.position, a.velocity = s[0], s[1]
        b.angle = s[3]
        b.position = s[2]
        b.velocity, b.angular_velocity = s[4], s[5]

    # -- geometry ------------------------------------------------------------------------------
    def keypoints(self) -> np.ndarray:
        return self.env.get_keypoints(self.env._block_shapes)

    def cost(self) -> float:
        """Mean squared keypoint distance to the goal pose (units^2)."""
        return float(np.mean(np.sum((self.keypoints() - self.goal_keypoints) ** 2, axis=-1)))

    def block_geometry(self, grow: float) -> Any:
        """The block as a shapely polygon grown by ``grow`` units."""
        return self.pusht.pymunk_to_shapely(self.env.block, self.env.block.shapes).buffer(grow)

    def agent(self) -> np.ndarray:
        return np.asarray(self.env.agent.position, dtype=np.float64)

    def rollout(self, targets: list[np.ndarray], teleport: np.ndarray | None = None) -> list[float]:
        """The cost after each of ``targets`` (one control step each), from the current state (or with
        the pusher placed at rest at ``teleport``); the state is restored afterwards."""
        saved = self.save()
        if teleport is not None:
            self.env.agent.position, self.env.agent.velocity = tuple(map(float, teleport)), (0.0, 0.0)
        costs = []
        for t in targets:
            self.env.step(np.asarray(t, dtype=np.float64))
            costs.append(self.cost())
        self.restore(saved)
        return costs

    # -- planning ------------------------------------------------------------------------------
    def candidates(self, stage: Stage) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(pre-contact point, push direction)`` pairs for the current block pose."""
        from shapely.geometry import (
            Point,  # deferred: optional dependency of the pusht extra
        )

        block = self.env.block
        geom = self.block_geometry(0.0)
        lo, hi = WORKSPACE
        out = []
        for a, b, n in self.edges:
            k = max(1, int(round(np.linalg.norm(b - a) / 30.0)))
            for f in (np.arange(k) + 0.5) / k:
                contact = np.array(block.local_to_world(tuple(a + f * (b - a))))
                normal = _rotate(n, block.angle)
                for angle in stage.angles:
                    d = -_rotate(normal, angle)
                    pre = contact - d * (AGENT_RADIUS + stage.gap)
                    if np.all(pre > lo) and np.all(pre < hi) and geom.distance(Point(*pre)) >= AGENT_RADIUS + 3:
                        out.append((pre, d))
        return out

    def path(self, start: np.ndarray, goal: np.ndarray) -> list[np.ndarray] | None:
        """A collision-free polyline from ``start`` to ``goal`` (waypoints after ``start``) or ``None``."""
        from shapely.geometry import (
            LineString,  # deferred: optional dependency of the pusht extra
        )

        blocked = self.block_geometry(AGENT_RADIUS + 2)
        ring = self.block_geometry(AGENT_RADIUS + 10).simplify(2.0)
        lo, hi = WORKSPACE
        nodes = [np.asarray(start, float), np.asarray(goal, float)]
        nodes += [np.array(p) for p in list(ring.exterior.coords)[:-1] if lo < p[0] < hi and lo < p[1] < hi]

        def free(a: np.ndarray, b: np.ndarray) -> bool:
            return np.linalg.norm(a - b) < 1e-9 or not blocked.intersects(LineString([a, b]))

        best, prev, queue, done = {0: 0.0}, {}, [(0.0, 0)], set()
        while queue:
            d, i = heapq.heappop(queue)
            if i in done:
                continue
            done.add(i)
            if i == 1:
                break
            for j in range(len(nodes)):
                if j not in done and free(nodes[i], nodes[j]):
                    nd = d + float(np.linalg.norm(nodes[i] - nodes[j]))
                    if nd < best.get(j, np.inf):
                        best[j], prev[j] = nd, i
                        heapq.heappush(queue, (nd, j))
        if 1 not in prev:
            return None
        out, i = [], 1
        while i != 0:
            out.append(nodes[i])
            i = prev[i]
        return out[::-1]


def push_targets(pre: np.ndarray, d: np.ndarray, dist: float, speed: float) -> list[np.ndarray]:
    n = max(1, int(np.ceil(dist / speed)))
    return [pre + d * dist * (i + 1) / n for i in range(n)]


class PushTExpert:
    """Observation (``pusht`` layout, metres) → pusher target (metres); see the module docstring.

    ``act`` follows a plan of :class:`Segment`\\ s and plans anew when it runs out. ``done`` is
    always true: Push-T ends at success, there is nothing to finish afterwards.
    """

    done = True

    def __init__(self) -> None:
        self.model = PushTModel()
        self.reset()

    def reset(self) -> None:
        self.plan: deque[Segment] = deque()
        self.segment_steps = 0
        self.pending: tuple[list[np.ndarray], float] | None = None  # push to re-check once the pusher settled
        self.last_agent: np.ndarray | None = None

    def _sync(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Put the model in the observed state; returns the pusher position (units)."""
        cloud = to_units(np.asarray(obs[CLOUD_KEY], np.float64)[:, :2])
        agent = to_units(np.asarray(obs[AGENT_KEY], np.float64))
        pos, angle = self.model.fit_block(cloud[:8])
        self.model.set_state(agent, pos, angle)
        return agent

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        agent = to_units(np.asarray(obs[AGENT_KEY], np.float64))
        moved = np.inf if self.last_agent is None else float(np.linalg.norm(agent - self.last_agent))
        self.last_agent = agent
        while self.plan:
            seg = self.plan[0]
            reached = np.linalg.norm(agent - seg.target) < seg.tol and (not seg.settle or moved < 1.0)
            if self.segment_steps >= seg.steps or (self.segment_steps > 0 and reached):
                self.plan.popleft()
                self.segment_steps = 0
                continue
            self.segment_steps += 1
            return to_metres(seg.target)
        if self.pending is not None:
            self._execute_pending(obs)
        else:
            self._decide(obs)
        return self.act(obs) if self.plan else to_metres(agent)

    def _execute_pending(self, obs: dict[str, np.ndarray]) -> None:
        """The pusher reached its pre-contact point: push as far as the push still helps from here."""
        targets, before = self.pending
        self.pending = None
        self._sync(obs)
        costs = self.model.rollout(targets)
        k = int(np.argmin(costs))
        if costs[k] < before:
            self.plan.extend(Segment(t, 0.0, 1) for t in targets[: k + 1])

    def _decide(self, obs: dict[str, np.ndarray]) -> None:
        from shapely.geometry import (
            Point,  # deferred: optional dependency of the pusht extra
        )
        from shapely.ops import (
            nearest_points,  # deferred: optional dependency of the pusht extra
        )

        model = self.model
        agent = self._sync(obs)
        geom = model.block_geometry(0.0)
        if geom.distance(Point(*agent)) < AGENT_RADIUS + 4:  # touching after a push: step back first
            q = np.array(nearest_points(geom, Point(*agent))[0].coords[0])
            away = (agent - q) / max(float(np.linalg.norm(agent - q)), 1e-6)
            self.plan.append(Segment(np.clip(agent + 14 * away, *WORKSPACE), 3.0, 3))
            return
        c0 = model.cost()
        first = next(i for i, s in enumerate(STAGES) if c0 > s.above or s is STAGES[-1])
        fallback = None
        for stage in STAGES[first:]:  # a finer stage when the coarse one finds nothing that helps
            scored = []
            for pre, d in model.candidates(stage):
                targets = push_targets(pre, d, stage.gap + stage.dist, stage.speed)
                costs = model.rollout(targets, teleport=pre)
                k = int(np.argmin(costs))
                scored.append((costs[k], len(scored), pre, targets[: k + 1]))
            scored.sort(key=lambda s: (s[0], s[1]))
            for cost, _, pre, targets in scored[:8]:
                path = model.path(agent, pre)
                if path is None:
                    continue
                if cost < 0.97 * c0:
                    self._approach(path, targets, c0)
                    return
                if fallback is None:
                    fallback = (path, targets)
                break
        if fallback is not None:  # nothing improves: take the least bad push, the state changes and planning goes on
            self._approach(*fallback, np.inf)
        else:
            self.plan.append(Segment(agent, 0.0, 1))

    def _approach(self, path: list[np.ndarray], targets: list[np.ndarray], before: float) -> None:
        for waypoint in path[:-1]:
            self.plan.append(Segment(waypoint, 12.0, 4))
        self.plan.append(Segment(path[-1], 2.0, 5, settle=True))
        self.pending = (targets, before)
