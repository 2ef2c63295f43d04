"""Noise schedule (closed form), forward process, DDIM sampler determinism and exactness."""

from __future__ import annotations

import math

import pytest
import torch

from pandora_policy.diffusion import DDIMSampler, NoiseSchedule, cosine_betas

torch.set_num_threads(1)


def _closed_form_alpha_bar(t: float, s: float = 0.008) -> float:
    return math.cos((t + s) / (1 + s) * math.pi / 2) ** 2


def test_cosine_schedule_matches_closed_form() -> None:
    sched = NoiseSchedule.cosine(100)
    f0 = _closed_form_alpha_bar(0.0)
    betas = sched.betas.tolist()
    assert len(betas) == 100
    assert max(betas) <= 0.999 + 1e-12
    assert all(b2 >= b1 for b1, b2 in zip(betas, betas[1:], strict=False))  # increasing noise
    # alpha_bar_t = f((t+1)/T) / f(0) until the 0.999 cap bites (only at the very end).
    for t in range(99):
        want = _closed_form_alpha_bar((t + 1) / 100) / f0
        assert sched.alphas_cumprod[t].item() == pytest.approx(want, rel=1e-9, abs=1e-12)
    assert betas[-1] == pytest.approx(0.999)
    assert torch.equal(cosine_betas(100), sched.betas)


def test_add_noise_is_the_forward_process() -> None:
    sched = NoiseSchedule.cosine(100)
    x0, eps = torch.randn(4, 16, 45), torch.randn(4, 16, 45)
    t = torch.tensor([0, 10, 50, 99])
    xt = sched.add_noise(x0, eps, t)
    for i, ti in enumerate(t.tolist()):
        ab = sched.alphas_cumprod[ti].item()
        assert torch.allclose(xt[i], math.sqrt(ab) * x0[i] + math.sqrt(1 - ab) * eps[i], atol=1e-5)


def test_ddim_timesteps_leading_spacing() -> None:
    s = DDIMSampler(NoiseSchedule.cosine(100), 10)
    assert s.timesteps.tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    with pytest.raises(ValueError):
        DDIMSampler(NoiseSchedule.cosine(100), 0)


def test_ddim_eta0_is_deterministic() -> None:
    sched = NoiseSchedule.cosine(100)
    net = torch.nn.Sequential(torch.nn.Linear(45, 45), torch.nn.Tanh())

    def denoise(i, x):
        return net(x)

    s = DDIMSampler(sched, 10, eta=0.0)
    x_init = torch.randn(2, 16, 45, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = s.sample(denoise, x_init.shape, torch.Generator().manual_seed(5), x_init=x_init)
        b = s.sample(denoise, x_init.shape, torch.Generator().manual_seed(99), x_init=x_init)
        c = s.sample(denoise, x_init.shape, torch.Generator().manual_seed(7))
        d = s.sample(denoise, x_init.shape, torch.Generator().manual_seed(7))
        noisy = DDIMSampler(sched, 10, eta=1.0)
        e = noisy.sample(denoise, x_init.shape, torch.Generator().manual_seed(5), x_init=x_init)
        f = noisy.sample(denoise, x_init.shape, torch.Generator().manual_seed(6), x_init=x_init)
    assert torch.equal(a, b)  # eta = 0: the generator only matters for the initial noise
    assert torch.equal(c, d)
    assert not torch.allclose(e, f)  # eta > 0 injects noise at every step


@pytest.mark.parametrize("steps", [1, 5, 10, 100])
def test_ddim_with_exact_noise_recovers_the_sample(steps: int) -> None:
    sched = NoiseSchedule.cosine(100)
    s = DDIMSampler(sched, steps)
    x0 = torch.rand(3, 16, 45) * 1.8 - 0.9  # inside the clip range
    sqrt_ab = {int(t): math.sqrt(sched.alphas_cumprod[int(t)].item()) for t in s.timesteps}

    def oracle(i, x):
        t = int(s.timesteps[i])
        return (x - sqrt_ab[t] * x0) / math.sqrt(1 - sqrt_ab[t] ** 2)

    out = s.sample(oracle, x0.shape, torch.Generator().manual_seed(0))
    assert torch.allclose(out, x0, atol=1e-4)


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_one_ddim_step_with_exact_noise_lands_on_the_previous_marginal(prediction: str) -> None:
    # At a mid timestep, x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps; one deterministic step
    # given the exact model output must land on sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps,
    # abar being the cumulative product of (1 - beta) (a step built from alpha_t = 1 - beta_t
    # alone lands elsewhere).
    sched = NoiseSchedule.cosine(100)
    s = DDIMSampler(sched, 10, prediction=prediction)
    i = 4
    t, t_prev = int(s.timesteps[i]), int(s.timesteps[i + 1])
    assert (t, t_prev) == (50, 40)
    abar = torch.cumprod(1 - cosine_betas(100), dim=0)
    gen = torch.Generator().manual_seed(3)
    x0 = torch.rand(2, 16, 45, generator=gen, dtype=torch.float64) * 1.8 - 0.9
    eps = torch.randn(2, 16, 45, generator=gen, dtype=torch.float64)
    x_t = abar[t].sqrt() * x0 + (1 - abar[t]).sqrt() * eps
    out = s.step(i, x_t, eps if prediction == "epsilon" else x0)
    want = abar[t_prev].sqrt() * x0 + (1 - abar[t_prev]).sqrt() * eps
    assert torch.allclose(out, want, atol=1e-9)


def test_ddim_clips_the_x0_estimate_to_the_normalised_bound() -> None:
    # Standardised targets reach several units; the default bound (min-max's 1) would cut them.
    sched = NoiseSchedule.cosine(100)
    x = torch.zeros(1, 16, 45, dtype=torch.float64)
    x0 = torch.full_like(x, 3.0)
    default = DDIMSampler(sched, 10, prediction="sample")
    wide = DDIMSampler(sched, 10, prediction="sample", clip=5.0)
    i = len(default.timesteps) - 1  # the last step lands on the x0 estimate itself
    assert torch.allclose(default.step(i, x, x0), torch.ones_like(x))
    assert torch.allclose(wide.step(i, x, x0), x0)
