"""Action heads (DDPM, DDIM, flow matching): schedules, sampler identities, mode coverage, CLI swap."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
import torch
import yaml
from helpers import REPO, ZOO
from helpers import run_equiform as equiform

from equiform.stages import ConditionalUnet1D, DDIMHead, DDPMHead, FlowMatchingHead
from equiform.stages.heads import ActionHead, DiffusionHead

HEAD_CONFIGS = {"ddpm": "DDPMHead", "ddim": "DDIMHead", "flow": "FlowMatchingHead", "flow_sample": "FlowMatchingHead"}

H = 8  # horizon of the toy problems; down_dims of length 2 need a multiple of 2


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """Training results depend on the reduction order, so pin the thread count (a tiny network is
    dispatch-bound anyway, and 2 threads on a shared 2-core machine were slower); restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_net() -> ConditionalUnet1D:
    return ConditionalUnet1D(down_dims=(16, 32), kernel_size=3, step_embed_dim=32)


def built(head: ActionHead, action_dim: int = 2, cond_dim: int = 3) -> ActionHead:
    head.build(action_dim, cond_dim, H)
    return head


# ---------------------------------------------------------------------------- schedules
def closed_form_alphas_cumprod(schedule: str, T: int) -> list[float]:
    """``alpha_bar_t`` from the definitions, in plain float64 Python (independent of the module)."""
    if schedule == "linear":  # DDPM: beta_i evenly spaced in [1e-4, 2e-2]
        out, prod = [], 1.0
        for i in range(T):
            prod *= 1 - (1e-4 + i * (2e-2 - 1e-4) / (T - 1))
            out.append(prod)
        return out

    # cosine (Nichol & Dhariwal): alpha_bar_t = f(t + 1) / f(0), f(u) = cos²((u/T + s)/(1 + s) · π/2)
    def f(u: float) -> float:
        return math.cos((u / T + 0.008) / 1.008 * math.pi / 2) ** 2

    out = [f(t + 1) / f(0) for t in range(T)]
    # f(T) = 0 would make the last beta 1; the schedule caps beta at 0.999
    out[-1] = out[-2] * (1 - 0.999)
    return out


@pytest.mark.parametrize("schedule", ["linear", "squaredcos_cap_v2"])
@pytest.mark.parametrize("T", [100, 1000])
def test_alphas_cumprod_match_closed_form(schedule, T):
    expected = torch.tensor(closed_form_alphas_cumprod(schedule, T), dtype=torch.float64)
    for cls in (DDPMHead, DDIMHead):
        got = cls(tiny_net(), num_train_timesteps=T, beta_schedule=schedule).alphas_cumprod
        err = (got - expected).abs().max().item()
        assert err < 1e-6, f"{cls.__name__} {schedule} T={T}: max |alpha_bar - closed form| = {err:.2e}"


# ---------------------------------------------------------------------------- sampler identities
def test_ddim_eta0_is_deterministic_given_the_initial_noise():
    torch.manual_seed(0)
    head = built(DDIMHead(tiny_net(), prediction_type="epsilon", clip_sample=False, num_inference_steps=10))
    cond = torch.randn(4, 3)
    g = torch.Generator().manual_seed(5)
    a = head.sample(cond, g)
    # eta = 0 draws nothing after the initial noise: the generator is exactly one (B, H, D) draw on
    g_ref = torch.Generator().manual_seed(5)
    torch.randn((4, H, 2), generator=g_ref)
    assert torch.equal(g.get_state(), g_ref.get_state())
    b = head.sample(cond, torch.Generator().manual_seed(5))
    assert (a - b).abs().max().item() == 0.0
    c = head.sample(cond, torch.Generator().manual_seed(6))
    assert (a - c).abs().max().item() > 1e-3  # the initial noise really is the only input


@pytest.mark.parametrize(
    "prediction_type, clip_sample, schedule",
    [("epsilon", False, "linear"), ("epsilon", True, "squaredcos_cap_v2"), ("sample", False, "squaredcos_cap_v2"),
     ("sample", True, "linear")],
)
def test_ddim_eta1_over_all_steps_reproduces_ddpm(prediction_type, clip_sample, schedule):
    torch.manual_seed(1)
    net = tiny_net()
    T = 100
    ddpm = built(DDPMHead(net, T, schedule, prediction_type, clip_sample))
    # DDPM recomputes eps from the clipped x_0; DDIM does so only with use_clipped_model_output
    ddim = built(DDIMHead(net, T, schedule, prediction_type, num_inference_steps=T, eta=1.0, clip_sample=clip_sample,
                          set_alpha_to_one=True, use_clipped_model_output=True))
    cond = torch.randn(4, 3)
    g_ddpm, g_ddim = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a, b = ddpm.sample(cond, g_ddpm), ddim.sample(cond, g_ddim)
    err = (a - b).abs().max().item()
    assert err < 1e-4, f"DDIM(eta=1, {T} steps) vs DDPM: max diff {err:.2e}"
    assert torch.equal(g_ddpm.get_state(), g_ddim.get_state())  # same number of draws, same order
    ddim.eta = 0.0
    assert (ddim.sample(cond, torch.Generator().manual_seed(3)) - a).abs().max().item() > 1e-3  # noise mattered


@pytest.mark.parametrize("kind", ["ddpm", "ddim", "ddim_eta", "flow", "flow_midpoint"])
def test_fixed_seed_gives_identical_samples(kind):
    torch.manual_seed(2)
    net = tiny_net()
    head = {
        "ddpm": lambda: DDPMHead(net, num_train_timesteps=20),
        "ddim": lambda: DDIMHead(net),
        "ddim_eta": lambda: DDIMHead(net, eta=0.5),
        "flow": lambda: FlowMatchingHead(net, num_inference_steps=4),
        "flow_midpoint": lambda: FlowMatchingHead(net, num_inference_steps=4, integrator="midpoint"),
    }[kind]()
    built(head)
    cond = torch.randn(3, 3)
    a = head.sample(cond, torch.Generator().manual_seed(11))
    b = head.sample(cond, torch.Generator().manual_seed(11))
    c = head.sample(cond, torch.Generator().manual_seed(12))
    assert a.shape == (3, H, 2)
    assert (a - b).abs().max().item() == 0.0
    assert (a - c).abs().max().item() > 1e-3


class ExactPointMassVelocity(ConditionalUnet1D):
    """The true velocity of the linear path to a point mass at ``target``: ``(target - x) / (1 - t)``."""

    def __init__(self, target: float, time_scale: float) -> None:
        super().__init__(down_dims=(16, 32))
        self.target, self.time_scale = target, time_scale

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        t = (t / self.time_scale).view(-1, 1, 1)  # undo the head's scaling: checks that it applies it
        return (self.target - x) / (1 - t)


@pytest.mark.parametrize("integrator", ["euler", "midpoint"])
@pytest.mark.parametrize("steps", [1, 4])
def test_flow_integrates_exact_velocity_to_the_target(integrator, steps):
    # straight paths make both integrators exact, for one step as for several
    head = built(FlowMatchingHead(ExactPointMassVelocity(0.3, 100.0), steps, integrator, 100.0, clip_sample=False))
    x = head.sample(torch.zeros(5, 3), torch.Generator().manual_seed(0))
    assert (x - 0.3).abs().max().item() < 1e-5


def test_flow_loss_is_zero_for_the_exact_velocity():
    head = built(FlowMatchingHead(ExactPointMassVelocity(0.3, 100.0), time_scale=100.0))
    actions = torch.full((16, H, 2), 0.3)
    # (target - x_t) / (1 - t) = x_1 - x_0 on the path
    assert head.loss(actions, torch.zeros(16, 3)).item() < 1e-4


class ExactPointMassSample(ConditionalUnet1D):
    """The exact data end of every path to a point mass at ``target``: ``x̂_1 = target``."""

    def __init__(self, target: float) -> None:
        super().__init__(down_dims=(16, 32))
        self.target = target

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return torch.full_like(x, self.target)


@pytest.mark.parametrize("integrator", ["euler", "midpoint"])
@pytest.mark.parametrize("steps", [1, 4])
def test_flow_sample_prediction_integrates_to_the_predicted_end(integrator, steps):
    head = built(FlowMatchingHead(ExactPointMassSample(0.3), steps, integrator, clip_sample=False, prediction_type="sample"))
    x = head.sample(torch.zeros(5, 3), torch.Generator().manual_seed(0))
    assert (x - 0.3).abs().max().item() < 1e-5
    # its loss regresses x̂_1 onto the data: zero for the exact end, whatever the noise and time
    assert head.loss(torch.full((16, H, 2), 0.3), torch.zeros(16, 3)).item() < 1e-6


def test_flow_sample_prediction_clamps_the_end_at_every_step():
    # a network that predicts far outside the action range: each step moves towards the clamped
    # end, so no state leaves the range of the initial noise and [-1, 1], and the chunk ends at 1
    head = built(FlowMatchingHead(ExactPointMassSample(5.0), 4, prediction_type="sample"))
    seen = []
    velocity = head.velocity

    def spy(x, t, cond):
        seen.append(x.abs().max().item())
        return velocity(x, t, cond)

    head.velocity = spy  # type: ignore[method-assign]
    noise = head.initial_noise(torch.zeros(2, 3), torch.Generator().manual_seed(0))
    x = head.sample(torch.zeros(2, 3), torch.Generator().manual_seed(0))
    assert torch.allclose(x, torch.ones_like(x))
    # each step is a convex combination of the state and the clamped end
    assert all(v <= max(1.0, noise.abs().max().item()) + 1e-6 for v in seen)


def test_loss_type_selects_l1_or_mse():
    pred, target = torch.zeros(2, H, 1), torch.full((2, H, 1), 2.0)
    assert DDPMHead(tiny_net(), loss_type="l1").regression_loss(pred, target).item() == pytest.approx(2.0)
    assert FlowMatchingHead(tiny_net(), loss_type="mse").regression_loss(pred, target).item() == pytest.approx(4.0)


def test_bad_arguments_name_the_parameter():
    with pytest.raises(ValueError, match="num_inference_steps must be in"):
        DDIMHead(tiny_net(), num_train_timesteps=10, num_inference_steps=11)
    with pytest.raises(ValueError, match="eta must be >= 0"):
        DDIMHead(tiny_net(), eta=-1.0)
    with pytest.raises(ValueError, match="prediction_type"):
        DDPMHead(tiny_net(), prediction_type="v_prediction")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="integrator"):
        FlowMatchingHead(tiny_net(), integrator="rk4")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="num_inference_steps must be >= 1"):
        FlowMatchingHead(tiny_net(), num_inference_steps=0)
    with pytest.raises(ValueError, match="loss_type"):
        FlowMatchingHead(tiny_net(), loss_type="huber")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="prediction_type"):
        FlowMatchingHead(tiny_net(), prediction_type="epsilon")  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="build"):
        DDPMHead(tiny_net()).sample(torch.zeros(1, 3))


# ---------------------------------------------------------------------------- mode coverage
def toy_batch(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Scalar condition ``c (n, 1)``: ``c = 0`` → actions ±1 (random sign), ``c = 1`` → 0.3; ``(n, H, 1)``."""
    c = (torch.rand(n, 1, generator=g) < 0.5).float()
    sign = torch.where(torch.rand(n, 1, generator=g) < 0.5, -1.0, 1.0)
    target = torch.where(c > 0, torch.full_like(sign, 0.3), sign)
    return target.view(n, 1, 1).expand(n, H, 1).contiguous(), c


def train(head: ActionHead, steps: int, seed: int = 0) -> ActionHead:
    """Adam, lr 2e-3 with cosine decay (the last weights are the settled ones), batch 256."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    built(head, action_dim=1, cond_dim=1)
    opt = torch.optim.Adam(head.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        actions, cond = toy_batch(256, g)
        loss = head.loss(actions, cond)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return head.eval()


@pytest.fixture(scope="module")
def trained_heads(one_thread: None) -> dict[str, ActionHead]:
    """Each head trained on the toy problem (a few hundred Adam steps, seed 0)."""
    # DDPM and DDIM share one training objective (DiffusionHead.loss): train it once and sample the
    # same network with both samplers. MSE rather than the authors' L1: at high noise the posterior
    # over the two modes is ~50/50 and every x0 between them minimises L1 equally, so the split
    # between the modes hinges on training noise (69/31 … 25/75 across seeds with L1 in our runs);
    # MSE learns the posterior mean that the samplers assume.
    ddpm = train(DDPMHead(tiny_net(), loss_type="mse"), steps=200)
    ddim = DDIMHead(ddpm.noise_net, loss_type="mse", num_inference_steps=10)
    ddim.build(1, 1, H)
    # the velocity target x1 - x0 carries the noise's variance, so flow needs more steps to sharpen
    flow = train(FlowMatchingHead(tiny_net(), num_inference_steps=10), steps=300)
    midpoint = FlowMatchingHead(flow.noise_net, num_inference_steps=5, integrator="midpoint")
    midpoint.build(1, 1, H)
    return {"ddpm": ddpm, "ddim": ddim, "flow": flow, "flow_midpoint": midpoint}


def test_ddpm_and_ddim_train_with_the_same_objective():
    assert DDPMHead.loss is DDIMHead.loss is DiffusionHead.loss


@pytest.mark.parametrize("kind", ["ddpm", "ddim", "flow", "flow_midpoint"])
def test_head_covers_both_modes_and_the_unimodal_mean(trained_heads, kind):
    head = trained_heads[kind]
    n = 200
    cond = torch.cat([torch.zeros(n, 1), torch.ones(n, 1)])
    x = head.sample(cond, torch.Generator().manual_seed(1)).mean(dim=(1, 2))  # mean over the horizon
    bimodal, unimodal = x[:n], x[n:]
    near_plus = ((bimodal - 1).abs() < 0.2).float().mean().item()
    near_minus = ((bimodal + 1).abs() < 0.2).float().mean().item()
    assert near_plus >= 0.3 and near_minus >= 0.3, f"{kind}: within 0.2 of +1: {near_plus:.2f}, of -1: {near_minus:.2f}"
    err = abs(unimodal.mean().item() - 0.3)
    assert err < 0.05, f"{kind}: unimodal sample mean {unimodal.mean().item():.3f}, target 0.3"


# ---------------------------------------------------------------------------- CLI swap
@pytest.mark.parametrize("head", sorted(HEAD_CONFIGS))
def test_swapping_the_head_by_config_fits(workdir, head):
    # small.yaml comes last: it shrinks the noise network of whichever head is selected
    r = equiform("fit", "--config", str(ZOO), "--config", str(REPO / "configs" / "head" / f"{head}.yaml"),
                 "--config", "small.yaml", "--data.path", "data.zarr", "--trainer.fast_dev_run=true", cwd=workdir)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr


def test_flow_overlay_keeps_the_noise_net_and_drops_ddim_args(workdir):
    # the fit runs above already prove no foreign key reaches a head (jsonargparse would reject it);
    # this checks what they cannot: the zoo's network survives the class_path change, and the
    # same-named args jsonargparse carries over (loss_type) take the fragment's values
    r = equiform("fit", "--config", str(ZOO), "--config", str(REPO / "configs" / "head" / "flow.yaml"),
                 "--print_config", cwd=workdir)
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = yaml.safe_load(r.stdout)["model"]["head"]
    assert cfg["class_path"] == "equiform.stages.FlowMatchingHead"
    assert cfg["init_args"]["noise_net"]["init_args"]["down_dims"] == [256, 512, 1024]  # the zoo's network
    assert not set(cfg["init_args"]) & {"num_train_timesteps", "beta_schedule", "set_alpha_to_one", "eta"}
    assert cfg["init_args"]["loss_type"] == "mse"  # restated by flow.yaml, not the zoo's DDIM l1
    assert cfg["init_args"]["prediction_type"] == "velocity"  # restated, not the zoo's DDIM "sample"
