"""The fast paths of the training step compute the same thing as the straightforward ones:
fused VN nonlinearity, float32 frame while training, cached denoiser input, fused
AdamW, bf16 autocast, and the allocator setting; equivariance holds in every precision mode."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import textwrap

import lightning as L
import pytest
import torch
from helpers import write_synthetic_store
from policy_helpers import box_samples, small_model_config

from datamodules import EpisodeDataModule
from equiform import EquiFormPolicy
from equiform.errors import UserInputError
from equiform.model.policy import DENOISED_KEY
from equiform.stages import PaperVNCanonicalEncoder, vn
from equiform.testing import policy_equivariance_error


def paper_like_config(precise_frame: str = "inference") -> dict:
    """The paper pipeline (geometric denoiser, the authors' encoder, contrastive, DDIM) at test size."""
    encoder = {"class_path": "equiform.stages.PaperVNCanonicalEncoder",
               "init_args": {"channels": 12, "frame_hidden": [24, 12], "point_dim": 16, "precise_frame": precise_frame,
                             "point_bf16": False}}  # float32 unless a test asks for bf16
    cfg = small_model_config(num_points=64, encoder=encoder)
    cfg["denoiser"] = {"class_path": "equiform.stages.GeometricDenoiser", "init_args": {"k": 16, "num_points": 64}}
    cfg["contrastive"] = {"class_path": "equiform.stages.EquivariantContrastive"}
    return cfg


def fixed_batch(policy, b: int = 4) -> dict:
    g = torch.Generator().manual_seed(0)
    pc = (torch.rand(b, 2, 256, 3, generator=g) - 0.5) * torch.tensor([0.6, 0.6, 0.3]) + torch.tensor([0.0, 0.0, 0.9])
    obs = {"point_cloud": pc, "eef_pos": torch.rand(b, 2, 1, 3, generator=g) * 0.3,
           "eef_rot": torch.eye(3).expand(b, 2, 1, 3, 3).contiguous(), "gripper": torch.rand(b, 2, 1, 2, generator=g) * 0.04}
    action = torch.cat([torch.rand(b, 16, 3, generator=g) * 0.3, torch.eye(3)[:2].flatten().expand(b, 16, 6),
                        torch.rand(b, 16, 1, generator=g)], -1)
    return {"obs": obs, "action": action}


def random_obs(seed: int = 0) -> dict[str, torch.Tensor]:
    """One raw observation (2 steps): a cloud on the faces of four boxes, an eef pose, a gripper."""
    g = torch.Generator().manual_seed(seed)
    which = torch.arange(256) % 4
    sizes = torch.rand(4, 3, generator=g) * torch.tensor([0.3, 0.2, 0.1]) + 0.02
    centres = (torch.rand(4, 3, generator=g) - 0.5) * torch.tensor([0.5, 0.5, 0.3]) + torch.tensor([0.0, 0.0, 0.9])
    local = torch.rand(2, 256, 3, generator=g) - 0.5
    axis = torch.randint(0, 3, (2, 256, 1), generator=g)
    local = local.scatter(-1, axis, torch.randint(0, 2, (2, 256, 1), generator=g).float() - 0.5)
    quat = torch.nn.functional.normalize(torch.randn(2, 4, generator=g), dim=-1)
    return {"point_cloud": local * sizes[which] + centres[which],
            "robot0_eef_pos": torch.rand(2, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 0.9]),
            "robot0_eef_quat": quat, "robot0_gripper_qpos": torch.rand(2, 2, generator=g) * 0.04}


@contextlib.contextmanager
def reference_nonlinearity():
    """Every VN layer through the autograd-ops formula (both entry points of the nonlinearity)."""
    fused, stacked = vn.vn_leaky_relu, vn.vn_leaky_relu_stacked
    vn.vn_leaky_relu = vn.vn_leaky_relu_reference
    vn.vn_leaky_relu_stacked = lambda qd, s: vn.vn_leaky_relu_reference(*qd.split(qd.shape[-1] // 2, dim=-1), s)
    try:
        yield
    finally:
        vn.vn_leaky_relu, vn.vn_leaky_relu_stacked = fused, stacked


def loss_and_grad(policy, batch, seed: int = 5) -> tuple[float, torch.Tensor]:
    policy.zero_grad(set_to_none=True)
    torch.manual_seed(seed)  # same diffusion noise, timesteps and augmentations for every path
    loss = policy._losses(policy.stages, batch)["loss"]
    loss.backward()
    grad = torch.cat([p.grad.flatten() for p in policy.stages.parameters() if p.grad is not None])
    return float(loss.detach()), grad


@pytest.mark.parametrize("slope", [0.0, 0.2])
def test_fused_vn_nonlinearity_equals_the_autograd_formula(slope):
    g = torch.Generator().manual_seed(0)
    q = torch.randn(3, 5, 3, 7, dtype=torch.float64, generator=g, requires_grad=True)
    d = torch.randn(3, 5, 3, 7, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: vn.vn_leaky_relu(a, b, slope), (q, d))
    up = torch.randn(3, 5, 3, 7, dtype=torch.float64, generator=g)
    fused, ref = vn.vn_leaky_relu(q, d, slope), vn.vn_leaky_relu_reference(q, d, slope)
    torch.testing.assert_close(fused, ref, rtol=0, atol=1e-14)
    for a, b in zip(torch.autograd.grad(fused, (q, d), up), torch.autograd.grad(ref, (q, d), up)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-13)
    with torch.no_grad():  # the no-grad (inference) branch
        torch.testing.assert_close(vn.vn_leaky_relu(q, d, slope), ref, rtol=0, atol=1e-14)
    # some features really point against their direction, so the test exercises both branches
    assert 0.2 < float(((q * d).sum(-2) < 0).double().mean()) < 0.8


def test_optimised_step_equals_the_straightforward_computation():
    """Same weights, same seeds, same batch, one lever at a time:
    - the cached denoised clouds give the identical loss and gradient (bit for bit);
    - the fused VN nonlinearity: loss to 1e-6 relative, gradient cosine 1 - 1e-6 (float64 frame
      both ways; the float32 stages after it round 1e-16 differences to a few ulps, and the L1
      loss's gradient flips on residuals at 0; the frame pass alone is compared in float64 below);
    - the float32 frame while training: loss to 1e-5 relative; the gradient's direction to 1e-3
      (the L1 loss's gradient flips sign on residuals that the frame's rounding moves across 0);
    - bf16 autocast: loss to 2e-2 relative (8 bits of mantissa), gradient cosine > 0.98 (0.9925
      and 0.9889 on two denoised batches that differ by the denoiser's float rounding, through
      the farthest point sampling that follows it: the bf16 cosine varies with the input at the
      1 % level)."""
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(paper_like_config("always"))
    policy.fit_normalizer(box_samples(policy, n_points=256))
    policy.train()
    raw = fixed_batch(policy)
    with torch.no_grad():
        denoised = policy.stages.denoiser(raw["obs"]["point_cloud"])
    cached = {"obs": {**{k: v for k, v in raw["obs"].items() if k != "point_cloud"}, DENOISED_KEY: denoised},
              "action": raw["action"]}
    enc = policy.stages.encoder
    cosine = torch.nn.functional.cosine_similarity

    with reference_nonlinearity():
        ref_loss, ref_grad = loss_and_grad(policy, raw)
        cached_loss, cached_grad = loss_and_grad(policy, cached)
    assert cached_loss == ref_loss and torch.equal(cached_grad, ref_grad)

    fused_loss, fused_grad = loss_and_grad(policy, cached)
    assert abs(fused_loss - ref_loss) <= 1e-6 * abs(ref_loss)
    assert float(cosine(fused_grad, ref_grad, dim=0)) > 1 - 1e-6

    enc.precise_frame = "inference"
    assert enc.frame_dtype(denoised) == torch.float32  # training mode: the float32 frame pass
    fast_loss, fast_grad = loss_and_grad(policy, cached)
    assert abs(fast_loss - ref_loss) <= 1e-5 * abs(ref_loss), (fast_loss, ref_loss)
    assert float(cosine(fast_grad, ref_grad, dim=0)) > 1 - 1e-3

    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf16_loss, bf16_grad = loss_and_grad(policy, cached)
    assert abs(bf16_loss - ref_loss) <= 2e-2 * abs(ref_loss), (bf16_loss, ref_loss)
    assert float(cosine(bf16_grad, ref_grad, dim=0)) > 0.98


def test_fused_frame_pass_gradient_equals_the_reference_in_float64():
    torch.manual_seed(0)
    enc = PaperVNCanonicalEncoder(channels=12, frame_hidden=(24, 12), point_dim=16, precise_frame="always").train()
    pts = torch.rand(3, 2, 96, 3, dtype=torch.float64)

    def grads() -> list[torch.Tensor]:
        enc.zero_grad(set_to_none=True)
        f = enc.frame(pts, 0)
        (f.rotation * torch.arange(9.0, dtype=torch.float64).view(3, 3)).sum().backward()
        return [p.grad.clone() for p in [*enc.vn.parameters(), *enc.regressor.parameters()]]

    fused = grads()
    with reference_nonlinearity():
        ref = grads()
    for a, b in zip(fused, ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("precise_frame", ["inference", "always", "never"])
def test_equivariant_in_every_frame_precision(precise_frame):
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(paper_like_config(precise_frame))
    policy.fit_normalizer(box_samples(policy, n_points=256))
    policy.eval()
    obs = random_obs()
    err = policy_equivariance_error(policy, obs, "SO3", n=8)
    # the float32 pipeline's tolerance (assert_equivariant's default) in every frame precision
    assert err.position_m < 1e-4 and err.rotation < 1e-4, err


def test_inference_ignores_bf16_autocast():
    """Lightning's ``precision="bf16-mixed"`` trains under autocast and also validates and
    predicts under it. Ten bf16 DDIM steps would turn bf16 rounding of the invariant features into
    centimetres of equivariance error (measured 1.9 cm here), so prediction switches autocast off:
    under autocast the policy is as equivariant as in float32 and predicts the same actions."""
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(paper_like_config())
    policy.fit_normalizer(box_samples(policy, n_points=256))
    policy.eval()
    obs = random_obs()
    plain = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        err = policy_equivariance_error(policy, obs, "SO3", n=8)
        under = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert err.position_m < 1e-4 and err.rotation < 1e-4, err
    assert torch.equal(plain, under)


def test_frame_precision_follows_the_mode():
    enc = PaperVNCanonicalEncoder(channels=6, frame_hidden=(12,), point_dim=8)
    pts = torch.rand(2, 2, 32, 3)
    enc.train()
    assert enc.frame_dtype(pts) == torch.float32
    enc.eval()
    assert enc.frame_dtype(pts) == torch.float64
    assert PaperVNCanonicalEncoder(precise_frame=True).precise_frame == "always"
    assert PaperVNCanonicalEncoder(precise_frame=False).frame_dtype(pts) == torch.float32
    with pytest.raises(UserInputError, match="precise_frame"):
        PaperVNCanonicalEncoder(precise_frame="sometimes")


def test_training_uses_fused_adamw(tmp_path):
    store = write_synthetic_store(tmp_path / "s.zarr", n_episodes=3, episode_length=20, n_points=64)
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(small_model_config())
    trainer = L.Trainer(accelerator="cpu", max_steps=2, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, limit_val_batches=0)
    trainer.fit(policy, datamodule=EpisodeDataModule(str(store), batch_size=8, val_ratio=0.0))
    assert trainer.optimizers[0].defaults["fused"] is True
    assert int(policy.ema_step) == 2


ALLOCATOR_CHILD = textwrap.dedent("""
    import resource, sys, torch
    import equiform.model.policy  # what `equiform fit` has imported when it sets the allocator (trainer_cli)
    from equiform.runtime import configure_allocator
    applied = configure_allocator() if sys.argv[1] == "on" else False
    x = torch.ones(1)
    for _ in range(3):  # warm up: the heap grows once
        y = torch.empty(64 * 2**20 // 4).fill_(1.0); del y
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):  # a step's large temporaries, allocated and freed
        y = torch.empty(64 * 2**20 // 4).fill_(1.0); del y
    print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_allocator_setting_stops_page_faults_on_reused_temporaries():
    def faults(mode: str, env: dict | None = None) -> tuple[str, int]:
        out = subprocess.run([sys.executable, "-c", ALLOCATOR_CHILD, mode], capture_output=True, text=True,
                             check=True, env=env).stdout.split()
        return out[0], int(out[1])

    applied, with_setting = faults("on")
    _, default = faults("off")
    assert applied == "True"
    # 10 x 64 MiB faulted in page by page (~160,000 faults) without it; reused heap pages with it
    # (with it, at most one 64 MiB block is faulted in once more when the heap grows)
    assert default > 100_000 and with_setting <= default / 5, (default, with_setting)
    import os
    applied, _ = faults("on", {**os.environ, "EQUIFORM_ALLOCATOR": "default"})
    assert applied == "False"


def test_checkpointed_pair_stage_equals_the_plain_one():
    from equiform.stages.aggregation import AggregationEncoder

    torch.manual_seed(0)
    plain = AggregationEncoder(dim=16, k=6).train()
    chunked = AggregationEncoder(dim=16, k=6, checkpoint_clouds=2).train()
    chunked.load_state_dict(plain.state_dict())
    pts = torch.rand(5, 40, 3)
    weights = torch.randn(5, 16)
    outs, grads = [], []
    for enc in (plain, chunked):
        out = enc(pts)
        (out * weights).sum().backward()
        outs.append(out.detach())
        grads.append(torch.cat([p.grad.flatten() for p in enc.parameters()]))
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-4, atol=1e-5)  # float32 sums in another order
    with pytest.raises(UserInputError, match="checkpoint_clouds"):
        AggregationEncoder(checkpoint_clouds=0)


def test_bf16_aggregation_encoder_trains_in_bf16_and_predicts_in_float32():
    from equiform.stages.aggregation import AggregationEncoder

    torch.manual_seed(0)
    plain = AggregationEncoder(dim=16, k=6)
    fast = AggregationEncoder(dim=16, k=6, bf16_training=True)
    fast.load_state_dict(plain.state_dict())
    pts = torch.rand(4, 48, 3)
    train_out = fast.train()(pts)
    assert train_out.dtype == torch.float32
    rel = float((train_out - plain.train()(pts)).norm() / plain(pts).norm())
    assert 0 < rel < 3e-2, rel  # bf16 rounding: not identical, but close
    with torch.no_grad():  # evaluation: the float32 computation exactly
        assert torch.equal(fast.eval()(pts), plain.eval()(pts))
    with pytest.raises(UserInputError, match="bf16_training"):
        AggregationEncoder(bf16_training="yes")


def test_fast_bf16_answers_per_device():
    from equiform.runtime import _cpu_has_native_bf16, fast_bf16

    assert fast_bf16("cpu") == _cpu_has_native_bf16()
    assert fast_bf16("meta") is False
