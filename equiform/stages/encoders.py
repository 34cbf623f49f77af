"""Encoder stage: observation → canonical frame ``(R, c)`` and conditioning features.

The policy calls an encoder in two steps, because normalization sits between them:

1. ``frame(points, reference_step)`` gives, per sample, a :class:`Frame`: rotation ``R (B, 3, 3)``
   and translation ``c (B, 3)`` of the canonical frame, computed in metric world coordinates
   (plus the equivariant features it came from, which the contrastive stage reuses);
2. the policy expresses everything in that frame and normalizes it;
3. ``features(points, state)`` turns the canonical, normalized observation into the head's
   condition ``(B, To * feature_dim)``.

``position_mode`` tells the normalizer whether positions arrive centred on the cloud centroid
(equivariant encoders) or in the world frame (DP3's identity frame).
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Protocol, runtime_checkable

import torch
from torch import nn

from equiform.errors import UserInputError
from equiform.geometry.neighbors import knn
from equiform.geometry.rotations import matrix_from_rot6d, yaw_rotation
from equiform.geometry.sampling import farthest_point_sample, gather_points
from equiform.stages.aggregation import AggregationEncoder
from equiform.stages.layer_norm_relu import layer_norm_relu, layer_norm_relu_max
from equiform.stages.vn import PaperVNPointNetwork, VNFrameRegressor, VNPointNetwork

PreciseFrame = Literal["inference", "always", "never"] | bool


#: How a policy normalizes positions for an encoder: around each cloud's centroid (the VN
#: encoders, whose frame is centred) or with the dataset's bounds (world-frame encoders).
PositionMode = Literal["centroid", "dataset"]


class Frame(NamedTuple):
    """A canonical frame per sample: world point ``x`` ↦ ``rotation^T (x - translation)``."""

    rotation: torch.Tensor  # (B, 3, 3)
    translation: torch.Tensor  # (B, 3)
    features: torch.Tensor | None = None  # (B, 3, C) equivariant features of the reference cloud


class PointEncoder(nn.Module):
    """Interface shared by all encoders."""

    position_mode: PositionMode = "dataset"
    feature_dim: int  # per observation step

    def build(self, state_dim: int) -> None:
        """Create the layers that depend on the dataset's state width (called by the policy)."""
        raise NotImplementedError

    def frame(self, points: torch.Tensor, reference_step: int) -> Frame:
        """``points (B, To, M, 3)`` metres → the canonical frame of each sample."""
        raise NotImplementedError

    def features(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``points (B, To, M, 3)``, ``state (B, To, S)`` (canonical, normalized) → ``(B, To * feature_dim)``."""
        raise NotImplementedError


@runtime_checkable
class EquivariantEncoder(Protocol):
    """An encoder whose frame comes from equivariant features (what the contrastive stage needs)."""

    group: str  # "SO3" or "SO2": the rotations the features are equivariant to

    def equivariant_features(self, centred: torch.Tensor) -> torch.Tensor:
        """``centred (B, M, 3)`` (a centred cloud, metres) → ``(B, 3, C)`` rotation-equivariant vectors."""
        ...


def _mlp(dims: list[int], layernorm: bool, final_activation: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        last = i == len(dims) - 2
        if not last or final_activation:
            if layernorm:
                layers.append(nn.LayerNorm(b))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class MLPPointEncoder(PointEncoder):
    """DP3's encoder: per-point MLP, max-pool, projection; state MLP. Identity frame.

    Not equivariant: it sees world-frame positions (about a fixed dataset-wide centre).
    """

    position_mode: PositionMode = "dataset"

    def __init__(
        self,
        point_channels: tuple[int, ...] = (64, 128, 256),
        point_out_dim: int = 64,
        state_channels: tuple[int, ...] = (64, 64),
        use_layernorm: bool = True,
    ) -> None:
        super().__init__()
        self.point_mlp = _mlp([3, *point_channels], use_layernorm, final_activation=True)
        self.point_proj = nn.Sequential(nn.Linear(point_channels[-1], point_out_dim), nn.LayerNorm(point_out_dim))
        self.state_channels = tuple(state_channels)
        self.state_mlp: nn.Module | None = None
        self.feature_dim = point_out_dim + self.state_channels[-1]

    def build(self, state_dim: int) -> None:
        if self.state_mlp is None:
            self.state_mlp = _mlp([state_dim, *self.state_channels], layernorm=False, final_activation=False)

    def frame(self, points: torch.Tensor, reference_step: int) -> Frame:
        b = points.shape[0]
        eye = torch.eye(3, dtype=points.dtype, device=points.device).expand(b, 3, 3)
        return Frame(eye, points.new_zeros(b, 3))

    def features(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        if self.state_mlp is None:
            raise RuntimeError("MLPPointEncoder.build(state_dim) must be called before use")
        b, to = points.shape[:2]
        point_feat = self.point_proj(self.point_mlp(points).amax(dim=-2))  # (B, To, F)
        state_feat = self.state_mlp(state)
        return torch.cat([point_feat, state_feat], dim=-1).reshape(b, to * self.feature_dim)


class LocalAggregationEncoder(nn.Module):
    """PointMLP-style invariant encoder: ``(B, N, 3) → (B, out_dim)``.

    A per-point embedding, then stages that each pick ``m`` centres by FPS, group their ``k``
    nearest neighbours and pool ``[f_j - f_c, f_c, x_j - x_c]`` through an MLP with a max, then a
    global max and a projection. Fed canonical clouds, its output is invariant.
    """

    def __init__(
        self,
        embed_dim: int = 32,
        stages: tuple[tuple[int, int, int], ...] = ((64, 16, 64), (16, 8, 128)),
        out_dim: int = 64,
    ) -> None:
        super().__init__()
        self.embed = nn.Sequential(nn.Linear(3, embed_dim), nn.LayerNorm(embed_dim), nn.ReLU())
        self.stages = tuple(tuple(s) for s in stages)
        self.mlps = nn.ModuleList()
        width = embed_dim
        for _, _, channels in self.stages:
            self.mlps.append(
                nn.Sequential(
                    nn.Linear(2 * width + 3, channels), nn.LayerNorm(channels), nn.ReLU(),
                    nn.Linear(channels, channels), nn.LayerNorm(channels), nn.ReLU(),
                )
            )
            width = channels
        self.out = nn.Sequential(nn.Linear(width, out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3)`` → ``(B, out_dim)``; equal to :meth:`forward_reference` to float rounding.

        The first linear map of a group, ``[f_j - f_c, f_c, x_j - x_c] W + b``, is computed as
        ``(f_j W_f + x_j W_x) - (f_c W_f + x_c W_x) + f_c W_c + b``: the per-point products once
        per point and gathered for the ``k`` neighbours, instead of a matmul over every pair's
        concatenated row.
        """
        x, f = points, self.embed(points)
        for (m, k, _), mlp in zip(self.stages, self.mlps):
            m, k = min(m, x.shape[1]), min(k, x.shape[1])
            with torch.no_grad():
                centre_idx = farthest_point_sample(x.detach(), m)
            _, nbr = knn(gather_points(x.detach(), centre_idx), x.detach(), k)
            first = mlp[0]
            width = f.shape[-1]
            w_f, w_c, w_x = first.weight.split([width, width, 3], dim=1)
            per_point = torch.addmm(x.reshape(-1, 3) @ w_x.T, f.reshape(-1, width), w_f.T).reshape(*f.shape[:2], -1)
            fc = gather_points(f, centre_idx)
            per_centre = torch.addmm(first.bias, fc.reshape(-1, width), w_c.T).reshape(*fc.shape[:2], 1, -1)
            pre = (gather_points(per_point, nbr) - gather_points(per_point, centre_idx).unsqueeze(2)).add_(per_centre)
            # [Linear,] LayerNorm, ReLU, Linear, LayerNorm, ReLU with the norms fused to their ReLUs, the
            # second with the max over the k neighbours (its gradient to the row of each maximum, where
            # amax's backward would compare, count and divide over every pair; the two differ only on
            # exact ties of a positive value)
            h = mlp[3](layer_norm_relu(pre, mlp[1]))
            x, f = gather_points(x, centre_idx), layer_norm_relu_max(h, mlp[4])
        return self.out(f.amax(dim=1))

    def forward_reference(self, points: torch.Tensor) -> torch.Tensor:
        """The pair-by-pair computation (main at 18110a8) that :meth:`forward` must equal."""
        x, f = points, self.embed(points)
        for (m, k, _), mlp in zip(self.stages, self.mlps):
            m, k = min(m, x.shape[1]), min(k, x.shape[1])
            with torch.no_grad():
                centre_idx = farthest_point_sample(x.detach(), m)
            centres, fc = gather_points(x, centre_idx), gather_points(f, centre_idx)
            _, nbr = knn(centres.detach(), x.detach(), k)
            xn, fn = gather_points(x, nbr), gather_points(f, nbr)  # (B, m, k, .)
            group = torch.cat([fn - fc.unsqueeze(2), fc.unsqueeze(2).expand_as(fn), xn - centres.unsqueeze(2)], dim=-1)
            x, f = centres, mlp(group).amax(dim=2)
        return self.out(f.amax(dim=1))


class VNCanonicalEncoder(PointEncoder):
    """EquiForm / Canonical Policy encoder: a Vector-Neuron network finds the frame.

    ``frame``: the reference step's cloud is centred on its centroid ``c``; the VN network maps it
    to equivariant features ``(B, 3, C)``, a VN regressor to two vectors, and Gram–Schmidt to
    ``R`` (``group="SO3"``). ``group="SO2"`` keeps only the yaw of the first vector about +z (the
    authors' choice; the second vector is the fallback when the first is vertical), so only
    rotations about +z are factored out.
    ``features``: an invariant local-aggregation encoder on the canonical cloud plus a state MLP.

    ``precise_frame`` runs the frame pass (VN network, regressor, Gram–Schmidt) in float64:
    the mean-pooled VN vectors of a centred cloud are small differences of large terms, and in
    float32 their rounding error, amplified by Gram–Schmidt, becomes ~1e-5 in ``R`` — 1e-4 m in
    the actions. ``"inference"`` (default) does so in eval mode (validation, ``predict_action``)
    and trains in float32, where a 1e-5 rotation error is far below the gradient noise and the
    float64 pass costs ~1.5x; ``True``/``"always"`` also trains in float64; ``False``/``"never"``
    keeps the input dtype. The frame pass never runs under autocast (bf16 breaks equivariance at
    1e-2). Devices without float64 (MPS) use the input dtype.

    ``compile_vn`` runs the VN network through ``torch.compile`` (the first call for each input
    shape compiles). Off by default and in the zoo recipes: the numba kernels the network calls on
    CPU are graph breaks for the compiler, and a compiled pure-PyTorch network measured only 1.25x
    faster than the eager one with the kernels on the zoo's 4 VN blocks (B = 32, N = 256), for
    21-41 s of compilation per shape — a training run has three (frame, contrastive view, the
    float64 validation frame) and every evaluation worker pays them again. Weights and
    checkpoints are the same either way.

    Degenerate clouds (a point, a line, a plane, fewer points than ``k``) still give a proper
    rotation: Gram–Schmidt falls back deterministically instead of dividing by zero.
    """

    position_mode: PositionMode = "centroid"

    def __init__(
        self,
        group: Literal["SO3", "SO2"] = "SO3",
        channels: int = 48,
        k: int = 10,
        num_blocks: int = 4,
        frame_hidden: tuple[int, ...] = (480, 240),
        point_encoder: LocalAggregationEncoder | None = None,
        state_channels: tuple[int, ...] = (64, 64),
        precise_frame: PreciseFrame = "inference",
        compile_vn: bool = False,
    ) -> None:
        super().__init__()
        self._assemble(
            group,
            VNPointNetwork(channels, k, num_blocks),
            VNFrameRegressor(channels, frame_hidden),
            point_encoder if point_encoder is not None else LocalAggregationEncoder(),
            state_channels,
            precise_frame,
            compile_vn,
        )

    def _assemble(
        self,
        group: str,
        vn: nn.Module,
        regressor: nn.Module,
        point_encoder: nn.Module,
        state_channels: tuple[int, ...],
        precise_frame: PreciseFrame,
        compile_vn: bool,
    ) -> None:
        """Set the stages shared by every VN encoder variant; ``point_encoder`` must have ``out_dim``."""
        if group not in ("SO3", "SO2"):
            raise UserInputError(
                f"{type(self).__name__}: group must be 'SO3' or 'SO2', got {group!r}; "
                "set --model.encoder.init_args.group=SO3 (full rotations) or SO2 (yaw about +z only)"
            )
        self.group = group
        modes = {True: "always", False: "never", "always": "always", "inference": "inference", "never": "never"}
        if precise_frame not in modes:
            raise UserInputError(
                f"{type(self).__name__}: precise_frame must be 'inference', 'always' or 'never' (or a bool), "
                f"got {precise_frame!r} (--model.encoder.init_args.precise_frame)"
            )
        self.precise_frame = modes[precise_frame]
        self.compile_vn = compile_vn
        self._compiled_vn = None  # built on first use, so deep copies (EMA) compile their own
        self.vn = vn
        self.regressor = regressor
        self.point_encoder = point_encoder
        self.state_channels = tuple(state_channels)
        self.state_mlp: nn.Module | None = None
        self.feature_dim = int(point_encoder.out_dim) + self.state_channels[-1]

    def build(self, state_dim: int) -> None:
        if self.state_mlp is None:
            self.state_mlp = _mlp([state_dim, *self.state_channels], layernorm=False, final_activation=False)

    def rotation_from_vectors(self, vectors: torch.Tensor) -> torch.Tensor:
        """Two equivariant vectors ``(B, 3, 2)`` → ``R (B, 3, 3)`` in the encoder's group."""
        if self.group == "SO3":
            return matrix_from_rot6d(torch.cat([vectors[..., 0], vectors[..., 1]], dim=-1))
        xy = vectors[:, :2, :]  # (B, 2, 2): horizontal parts of both vectors
        norms = torch.linalg.vector_norm(xy, dim=1)  # (B, 2)
        tiny = torch.finfo(vectors.dtype).eps
        use_first = norms[:, 0] > tiny
        v = torch.where(use_first[:, None], xy[..., 0], xy[..., 1])
        # both vertical (or zero): yaw 0, deterministic
        v = torch.where((norms.amax(dim=1) > tiny)[:, None], v, torch.tensor([1.0, 0.0], dtype=v.dtype, device=v.device))
        return yaw_rotation(torch.atan2(v[:, 1], v[:, 0]))

    def equivariant_features(self, centred: torch.Tensor) -> torch.Tensor:
        """Centred cloud ``(B, N, 3)`` → ``(B, 3, C)`` (the contrastive stage's Ψ), outside autocast
        (a bf16 VN pass is neither equivariant to 1e-5 nor faster on CPU); bf16 input runs in float32."""
        if centred.dtype in (torch.bfloat16, torch.float16):
            centred = centred.float()
        with torch.autocast(device_type=centred.device.type, enabled=False):
            if not self.compile_vn:
                return self.vn(centred)
            if self._compiled_vn is None:
                self._compiled_vn = torch.compile(self.vn.forward)
            return self._compiled_vn(centred)

    def frame_dtype(self, points: torch.Tensor) -> torch.dtype:
        """The frame pass's dtype for ``points``: float64 as :attr:`precise_frame` says, else float32
        (float64 input stays float64)."""
        precise = self.precise_frame == "always" or (self.precise_frame == "inference" and not self.training)
        if precise and points.device.type != "mps":
            return torch.float64
        return points.dtype if points.dtype == torch.float64 else torch.float32

    def frame(self, points: torch.Tensor, reference_step: int) -> Frame:
        ref = points[:, reference_step]
        with torch.autocast(device_type=ref.device.type, enabled=False):
            ref_hi = ref.to(self.frame_dtype(ref))
            centroid = ref_hi.mean(dim=1)
            z = self.equivariant_features(ref_hi - centroid.unsqueeze(1))
            rotation = self.rotation_from_vectors(self.regressor(z))
        return Frame(rotation.to(ref.dtype), centroid.to(ref.dtype), z.to(ref.dtype))

    def features(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        if self.state_mlp is None:
            raise RuntimeError("VNCanonicalEncoder.build(state_dim) must be called before use")
        b, to, n, _ = points.shape
        point_feat = self.point_encoder(points.reshape(b * to, n, 3)).reshape(b, to, -1)
        return torch.cat([point_feat, self.state_mlp(state)], dim=-1).reshape(b, to * self.feature_dim)


class PaperVNCanonicalEncoder(VNCanonicalEncoder):
    """The encoder the paper describes ("follows Canonical Policy"), layer by layer as the authors' released code has it
    reads the authors' code; the frame and features contract is :class:`VNCanonicalEncoder`'s.

    * frame: :class:`~equiform.stages.vn.PaperVNPointNetwork` (normalized graph features, ``k``
      neighbours, two VN layers per block; 57,744 parameters at the defaults) and a
      :class:`~equiform.stages.vn.VNFrameRegressor` of the authors' ``VNLinearAct`` layers
      (426,720), Gram–Schmidt; computed in metric coordinates on the reference step's centred
      cloud, so it is exactly equivariant (the authors' min–max-normalized canonicalization is not).
    * features: :class:`~equiform.stages.aggregation.AggregationEncoder` (645,824) on all points of
      every observation step's canonical cloud, and a state MLP ``S → 64 → ReLU → 64`` (4,800 at
      ``S = 9``); the condition is ``To · (point_dim + 64)``.

    :class:`VNCanonicalEncoder` with its defaults is the small encoder (51 k-parameter FPS-stage
    point encoder, one VN layer per block, unnormalized graph features): ``configs/encoder/vn_small.yaml``.

    Args:
        group: ``"SO3"`` or ``"SO2"`` (yaw only, the authors' released behaviour).
        channels, k, num_blocks: the VN network's width, neighbours and blocks (48, 10, 4).
        frame_hidden: the regressor's hidden widths (480, 240).
        point_dim, point_k: the aggregation encoder's ``D`` and neighbours (64, 10).
        point_checkpoint: the aggregation encoder's ``checkpoint_clouds`` (activation checkpointing
            of its pair stage in chunks of this many clouds; ``None`` keeps all activations).
        point_bf16: the aggregation encoder's ``bf16_training``: bf16 autocast while training
            (``"auto"``, default: where bf16 matmuls are fast, :func:`equiform.runtime.fast_bf16`).
        state_channels: the state MLP's widths (64, 64).
        precise_frame, compile_vn: as in :class:`VNCanonicalEncoder`.
    """

    def __init__(
        self,
        group: Literal["SO3", "SO2"] = "SO3",
        channels: int = 48,
        k: int = 10,
        num_blocks: int = 4,
        frame_hidden: tuple[int, ...] = (480, 240),
        point_dim: int = 64,
        point_k: int = 10,
        state_channels: tuple[int, ...] = (64, 64),
        precise_frame: PreciseFrame = "inference",
        compile_vn: bool = False,
        point_checkpoint: int | None = None,
        point_bf16: bool | Literal["auto"] = "auto",
    ) -> None:
        PointEncoder.__init__(self)
        self._assemble(
            group,
            PaperVNPointNetwork(channels, k, num_blocks),
            VNFrameRegressor(channels, frame_hidden, direction_from_output=True),
            AggregationEncoder(point_dim, point_k, checkpoint_clouds=point_checkpoint, bf16_training=point_bf16),
            state_channels,
            precise_frame,
            compile_vn,
        )
