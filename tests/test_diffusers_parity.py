"""DDIMHead / DDPMHead against diffusers' schedulers (the authors' sampler): alphas, every single
step, and a full 10-step trajectory from the same noise. Dev-only: skipped without diffusers."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from equiform.stages import DDIMHead, DDPMHead

diffusers = pytest.importorskip("diffusers")

B, H, D, C = 3, 8, 4, 5


class FixedLinearNet(nn.Module):
    """A deterministic stand-in for the noise network: ``out = slope·x + 0.3 t/T + 0.2 mean(cond)``.

    With slope 1.4, ``x_0`` estimates regularly leave ``[-1, 1]``, so clipping (and hence
    ``use_clipped_model_output``) really matters; without clipping a slope below 1 keeps the
    trajectory bounded. Records every ``(x_t, t)`` it is fed.
    """

    horizon_multiple = 1

    def __init__(self, num_train_timesteps: int, slope: float = 1.4) -> None:
        super().__init__()
        self.T, self.slope = num_train_timesteps, slope
        self.calls: list[tuple[torch.Tensor, int]] = []

    def build(self, action_dim: int, cond_dim: int) -> None:
        pass

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        self.calls.append((x.clone(), int(t[0])))
        return self.slope * x + 0.3 * t.to(x.dtype).view(-1, 1, 1) / self.T + 0.2 * cond.mean(dim=-1).view(-1, 1, 1)


def built(head):
    head.build(D, C, H)
    return head


@pytest.mark.parametrize("schedule", ["squaredcos_cap_v2", "linear"])
@pytest.mark.parametrize("T", [10, 100])
def test_alphas_cumprod_match_diffusers(schedule, T):
    for ours_cls, theirs_cls in ((DDPMHead, diffusers.DDPMScheduler), (DDIMHead, diffusers.DDIMScheduler)):
        ours = ours_cls(FixedLinearNet(T), num_train_timesteps=T, beta_schedule=schedule, **(
            {"num_inference_steps": min(10, T)} if ours_cls is DDIMHead else {}))
        theirs = theirs_cls(num_train_timesteps=T, beta_schedule=schedule)
        err = (ours.alphas_cumprod - theirs.alphas_cumprod.double()).abs().max().item()
        assert err < 1e-5, f"{ours_cls.__name__} {schedule} T={T}: {err:.2e}"


DDIM_CASES = [
    # prediction_type, use_clipped_model_output, eta, set_alpha_to_one, schedule
    ("sample", False, 0.0, True, "squaredcos_cap_v2"),  # the authors' configuration
    ("sample", True, 0.0, True, "squaredcos_cap_v2"),
    ("epsilon", False, 0.0, True, "linear"),
    ("epsilon", True, 0.0, False, "squaredcos_cap_v2"),
    ("sample", False, 1.0, False, "squaredcos_cap_v2"),
    ("epsilon", False, 0.5, True, "linear"),
]


@pytest.mark.parametrize("prediction_type, clipped, eta, alpha_to_one, schedule", DDIM_CASES)
def test_ddim_matches_diffusers_step_by_step_and_over_a_trajectory(prediction_type, clipped, eta, alpha_to_one, schedule):
    T, n = 100, 10
    net = FixedLinearNet(T)
    head = built(DDIMHead(net, T, schedule, prediction_type, num_inference_steps=n, eta=eta, clip_sample=True,
                          set_alpha_to_one=alpha_to_one, use_clipped_model_output=clipped))
    sched = diffusers.DDIMScheduler(num_train_timesteps=T, beta_schedule=schedule, prediction_type=prediction_type,
                                    clip_sample=True, set_alpha_to_one=alpha_to_one)
    sched.set_timesteps(n)
    assert [int(t) for t in sched.timesteps] == head.timesteps()
    cond = torch.randn(B, C, generator=torch.Generator().manual_seed(0))

    ours = head.sample(cond, torch.Generator().manual_seed(7))
    states = [x for x, _ in net.calls] + [ours]
    assert [t for _, t in net.calls] == head.timesteps()

    # every step, each from our own x_t, with the noise our sampler drew at that step
    g = torch.Generator().manual_seed(7)
    torch.randn((B, H, D), generator=g)  # the initial draw
    worst_step = 0.0
    for i, t in enumerate(head.timesteps()):
        x_t = states[i]
        step_noise = torch.randn((B, H, D), generator=g) if eta > 0 else None
        out = net(x_t, torch.full((B,), t), cond)
        prev = sched.step(out, t, x_t, eta=eta, use_clipped_model_output=clipped, variance_noise=step_noise).prev_sample
        worst_step = max(worst_step, (prev - states[i + 1]).abs().max().item())
    assert worst_step < 1e-5, worst_step

    # diffusers' own loop from the same initial noise: the whole trajectory
    g = torch.Generator().manual_seed(7)
    x = torch.randn((B, H, D), generator=g)
    for t in sched.timesteps:
        out = net(x, torch.full((B,), int(t)), cond)
        x = sched.step(out, t, x, eta=eta, use_clipped_model_output=clipped, generator=g if eta > 0 else None).prev_sample
    err = (x - ours).abs().max().item()
    assert err < 1e-5, err


def test_use_clipped_model_output_really_changes_the_trajectory():
    """The flag is not vacuous with this model: the visited states differ, and the default is the
    authors' (diffusers' default ``use_clipped_model_output=False``)."""
    cond = torch.randn(B, C, generator=torch.Generator().manual_seed(0))
    default = built(DDIMHead(FixedLinearNet(100)))
    assert default.use_clipped_model_output is False
    clipped = built(DDIMHead(FixedLinearNet(100), use_clipped_model_output=True))
    default.sample(cond, torch.Generator().manual_seed(1))
    clipped.sample(cond, torch.Generator().manual_seed(1))
    diff = max((a - b).abs().max().item() for (a, _), (b, _) in zip(default.noise_net.calls, clipped.noise_net.calls))
    assert diff > 0.5, diff


DDPM_CASES = [
    # prediction_type, clip_sample, schedule
    ("sample", True, "squaredcos_cap_v2"),
    ("epsilon", True, "linear"),
    ("sample", False, "linear"),
]


@pytest.mark.parametrize("prediction_type, clip, schedule", DDPM_CASES)
def test_ddpm_matches_diffusers_step_by_step_and_over_a_trajectory(prediction_type, clip, schedule):
    T = 10  # DDPM visits every training step: a full 10-step trajectory
    net = FixedLinearNet(T, slope=1.4 if clip else 0.8)
    head = built(DDPMHead(net, T, schedule, prediction_type, clip))
    sched = diffusers.DDPMScheduler(num_train_timesteps=T, beta_schedule=schedule, prediction_type=prediction_type,
                                    clip_sample=clip, variance_type="fixed_small")
    sched.set_timesteps(T)
    cond = torch.randn(B, C, generator=torch.Generator().manual_seed(0))

    ours = head.sample(cond, torch.Generator().manual_seed(9))
    states = [x for x, _ in net.calls] + [ours]
    assert [t for _, t in net.calls] == list(range(T - 1, -1, -1))

    g = torch.Generator().manual_seed(9)
    torch.randn((B, H, D), generator=g)
    worst_step = 0.0
    for i, t in enumerate(range(T - 1, -1, -1)):
        out = net(states[i], torch.full((B,), t), cond)
        prev = sched.step(out, t, states[i], generator=g).prev_sample  # draws for t > 0, as ours does
        worst_step = max(worst_step, (prev - states[i + 1]).abs().max().item())
    assert worst_step < 1e-5, worst_step

    g = torch.Generator().manual_seed(9)
    x = torch.randn((B, H, D), generator=g)
    for t in sched.timesteps:
        x = sched.step(net(x, torch.full((B,), int(t)), cond), t, x, generator=g).prev_sample
    err = (x - ours).abs().max().item()
    assert err < 1e-5, err
    assert (ours - states[0]).abs().max().item() > 0.1  # the trajectory really moved
