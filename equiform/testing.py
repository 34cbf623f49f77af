"""Numerical equivariance checks for policies and encoders, for users' stages as for ours.

``assert_equivariant(policy, obs)`` moves a raw observation by random rigid motions
``x ↦ R x + t`` (:func:`equiform.model.processor.transform_observation`), runs the policy on the moved
and the original observations with the same diffusion noise, and checks
``policy(T·obs) == T·policy(obs)`` in metres (positions) and in rot6d units (orientations).
``assert_equivariant(encoder, points)`` checks an encoder's contract instead: its frame moves with
the cloud (``R_T = R·R_0``, ``c_T = R·c_0 + t``) and its features are unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import torch

from equiform.geometry.rotations import random_rotation, yaw_rotation
from equiform.model.canonical import points_to_frame
from equiform.model.processor import (
    action_from_raw,
    join_action,
    split_action,
    transform_action,
    transform_observation,
)

Group = Literal["SO3", "SO2"]


@dataclass(frozen=True)
class EquivarianceError:
    """Largest deviations over the tested motions."""

    position_m: float  # policy: action positions (metres); encoder: frame origin (metres)
    rotation: float  # policy: rot6d entries; encoder: frame rotation matrix entries
    features: float = 0.0  # encoder only: invariant features


def random_motions(
    n: int, group: Group = "SO3", max_translation: float = 0.5, seed: int = 0, dtype: torch.dtype = torch.float64,
    planar: bool = False,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``n`` random rigid motions ``(R (3, 3), t (3,))``: uniform rotations in SO(3) (or yaws in
    SO(2) about +z) and translations of length up to ``max_translation`` metres (``planar``: in
    the plane z = 0, what a planar task's positions can follow)."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        if group == "SO3":
            R = random_rotation((), generator=gen, dtype=dtype)
        else:
            R = yaw_rotation((torch.rand((), generator=gen, dtype=dtype) * 2 - 1) * math.pi)
        t = torch.randn(3, generator=gen, dtype=dtype)
        if planar:
            t[2] = 0.0
        t = t / t.norm() * max_translation * torch.rand((), generator=gen, dtype=dtype)
        out.append((R, t))
    return out


def policy_equivariance_error(
    policy, obs: Mapping[str, torch.Tensor], group: Group = "SO3", n: int = 20, seed: int = 0
) -> EquivarianceError:
    """Max over ``n`` random motions of ``|policy(T obs) - T policy(obs)|`` (one batch, same noise per row).

    ``obs``: one raw observation, each key ``(To, ...)``, in the policy's dtype.
    """
    schema = policy.schema
    dtype = next(policy.parameters()).dtype
    motions = random_motions(n, group, seed=seed, dtype=dtype, planar=schema.planar)
    batched = {k: v.expand(n, *v.shape) for k, v in obs.items()}
    moved = {k: torch.stack([transform_observation(schema, obs, R, t)[k] for R, t in motions]) for k in obs}
    base = action_from_raw(schema, policy.predict_action(batched, generator=torch.Generator().manual_seed(1)), dtype)
    pred = action_from_raw(schema, policy.predict_action(moved, generator=torch.Generator().manual_seed(1)), dtype)
    expected = torch.stack([transform_action(schema, base[i], R, t) for i, (R, t) in enumerate(motions)])
    pos, six, _ = split_action((pred - expected).abs(), schema.action_layout)
    if six.numel() == 0:  # an action without orientation (a planar pusher)
        return EquivarianceError(float(pos.amax()), 0.0)
    return EquivarianceError(float(pos.amax()), float(six.amax()))


def encoder_equivariance_error(
    encoder, points: torch.Tensor, group: Group = "SO3", n: int = 20, seed: int = 0, reference_step: int = 0,
    state: torch.Tensor | None = None,
) -> EquivarianceError:
    """For a cloud ``points (To, N, 3)``: frame covariance and feature invariance under ``n`` motions.

    With ``state (To, S)`` (an invariant, canonical state), features are computed on the canonical
    cloud ``R^T (x - c)`` of each moved copy, so an equivariant encoder gives the same features for
    every copy.
    """

    motions = random_motions(n, group, seed=seed, dtype=points.dtype)
    clouds = torch.stack([points] + [points @ R.T + t for R, t in motions])  # (1 + n, To, N, 3)
    frame = encoder.frame(clouds, reference_step)
    R0, c0 = frame.rotation[0], frame.translation[0]
    rot_err = max(float((frame.rotation[i + 1] - R @ R0).abs().max()) for i, (R, _) in enumerate(motions))
    pos_err = max(float((frame.translation[i + 1] - (R @ c0 + t)).abs().max()) for i, (R, t) in enumerate(motions))
    canon = points_to_frame(frame.rotation, frame.translation, clouds)
    feat_err = 0.0
    if state is not None:
        feats = encoder.features(canon, state.expand(clouds.shape[0], *state.shape))
        feat_err = float((feats[1:] - feats[:1]).abs().max())
    return EquivarianceError(pos_err, rot_err, feat_err)


def assert_equivariant(
    module,
    obs: Mapping[str, torch.Tensor] | torch.Tensor,
    group: Group = "SO3",
    n: int = 20,
    atol_m: float | None = None,
    atol_rot: float | None = None,
    seed: int = 0,
    state: torch.Tensor | None = None,
) -> EquivarianceError:
    """Assert that a policy (``obs``: a raw observation dict) or an encoder (``obs``: a cloud
    ``(To, N, 3)``, with an optional invariant ``state (To, S)`` to check its features too) is
    equivariant under ``n`` random rigid motions of ``group``.

    Tolerances default to 1e-4 (float32) / 1e-9 (float64), in metres for positions and in matrix
    or rot6d entries for orientations. Returns the measured errors; raises ``AssertionError``
    naming the largest error otherwise.
    """
    is_policy = isinstance(obs, Mapping)
    dtype = next(module.parameters()).dtype if is_policy else obs.dtype
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    atol_m = tol if atol_m is None else atol_m
    atol_rot = tol if atol_rot is None else atol_rot
    was_training = module.training
    module.eval()
    with torch.no_grad():
        err = (policy_equivariance_error(module, obs, group, n, seed) if is_policy
               else encoder_equivariance_error(module, obs, group, n, seed, state=state))
    module.train(was_training)
    failures = []
    if err.position_m > atol_m:
        failures.append(f"position error {err.position_m:.3g} m > {atol_m:.3g} m")
    if err.rotation > atol_rot:
        failures.append(f"rotation error {err.rotation:.3g} > {atol_rot:.3g}")
    if err.features > atol_rot:
        failures.append(f"feature error {err.features:.3g} > {atol_rot:.3g}")
    if failures:
        raise AssertionError(f"{type(module).__name__} is not {group}-equivariant: " + "; ".join(failures))
    return err


def box_normalizer_samples(policy, n_windows: int = 8, n_points: int = 256, centre=(0.0, 0.0, 0.9), size: float = 0.6,
                seed: int = 3) -> dict:
    """``EpisodeDataModule.normalizer_samples``-style samples whose clouds, end-effector and action
    positions fill a ``size`` m box around ``centre``: ``policy.fit_normalizer(box_normalizer_samples(policy))``
    gives an untrained policy a plausible normalizer (tests, benchmarks)."""
    gen = torch.Generator().manual_seed(seed)
    c = torch.tensor(centre)
    box = lambda *s: (torch.rand(*s, 3, generator=gen) - 0.5) * size + c  # noqa: E731
    schema = policy.schema
    arms, h, to = schema.num_arms, policy.horizon, policy.n_obs_steps
    g, ga, layout = schema.state_gripper_dim, schema.action_gripper_dim, schema.action_layout
    planar = torch.tensor([1.0, 1.0, 0.0]) if schema.planar else torch.ones(3)  # planar roles lie on z = 0
    c_planar = c * planar
    flat = lambda *s: (torch.rand(*s, 3, generator=gen) - 0.5) * size * planar + c_planar  # noqa: E731
    box_or_flat = flat if schema.planar else box
    cols = torch.tensor([[1.0, 0, 0], [0, -1, 0]])[: layout.rotation_width // 3]
    action = join_action(box_or_flat(n_windows, h, arms), cols.expand(n_windows, h, arms, *cols.shape),
                         torch.rand(n_windows, h, arms, ga, generator=gen) * 2 - 1, layout)
    obs = {"point_cloud": box_or_flat(n_windows, to, n_points), "eef_pos": box_or_flat(n_windows, to, arms),
           "gripper": torch.rand(n_windows, to, arms, g, generator=gen) * 0.04}
    if schema.state_layout.rotation:
        obs["eef_rot"] = torch.eye(3).expand(n_windows, to, arms, 3, 3)
    return {
        "windows": {"obs": obs, "action": action},
        "gripper": torch.rand(64, arms, g, generator=gen) * 0.04,
        "action": action.flatten(0, 1),
    }
