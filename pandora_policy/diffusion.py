"""Noise schedules, the DDPM epsilon-prediction loss, and the DDIM sampler.

Conventions follow diffusers' ``DDPMScheduler`` / ``DDIMScheduler`` as used by Diffusion Policy:
``T`` training steps with the ``squaredcos_cap_v2`` (cosine, Nichol & Dhariwal 2021) schedule,
epsilon prediction, DDIM "leading" timestep spacing, ``set_alpha_to_one=True``, and the predicted
clean sample clipped to the normalised range [-1, 1].
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

_COSINE_S = 0.008  # Nichol & Dhariwal's offset that keeps beta_0 from being too small.
_MAX_BETA = 0.999  # diffusers' cap that avoids a singularity at t = T.
_CLIP_SAMPLE = 1.0  # min-max normalised targets live in [-1, 1] (standardised ones: see Normalizer).


def cosine_alpha_bar(t: torch.Tensor | float) -> torch.Tensor:
    """The closed-form cumulative signal level alpha_bar(t) for t in [0, 1] (not normalised)."""
    t = torch.as_tensor(t, dtype=torch.float64)
    return torch.cos((t + _COSINE_S) / (1 + _COSINE_S) * math.pi / 2) ** 2


def cosine_betas(num_steps: int) -> torch.Tensor:
    """``squaredcos_cap_v2`` betas, float64 (num_steps,), exactly as diffusers computes them."""
    i = torch.arange(num_steps, dtype=torch.float64)
    ratio = cosine_alpha_bar((i + 1) / num_steps) / cosine_alpha_bar(i / num_steps)
    return torch.clamp(1 - ratio, max=_MAX_BETA)


@dataclass
class NoiseSchedule:
    """The DDPM forward process q(x_t | x_0) for ``num_steps`` steps.

    Attributes:
        num_steps: T, the number of training diffusion steps.
        betas: (T,) float64.
        alphas_cumprod: (T,) float64, alpha_bar_t = prod_{s<=t} (1 - beta_s).
    """

    num_steps: int
    betas: torch.Tensor
    alphas_cumprod: torch.Tensor

    @classmethod
    def cosine(cls, num_steps: int = 100) -> NoiseSchedule:
        betas = cosine_betas(num_steps)
        return cls(num_steps, betas, torch.cumprod(1 - betas, dim=0))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps, for steps ``t`` (B,)."""
        ab = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)
        shape = (-1,) + (1,) * (x0.dim() - 1)
        return ab.sqrt().view(shape) * x0 + (1 - ab).sqrt().view(shape) * noise


PREDICTIONS = ("epsilon", "sample")


def check_prediction(prediction: str) -> None:
    if prediction not in PREDICTIONS:
        raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")


def ddpm_loss(
    model: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    schedule: NoiseSchedule,
    x0: torch.Tensor,
    generator: torch.Generator | None = None,
    reduction: str = "mean",
    prediction: str = "epsilon",
) -> torch.Tensor:
    """DDPM MSE: ``model(x_t, t)`` should recover the noise added to ``x0`` (epsilon prediction)
    or ``x0`` itself (sample prediction, ``pandora train``'s default: it needs no identity path
    through the net and so learns far faster on short CPU schedules).

    Args:
        model: maps (noisy sample (B, ...), steps (B,)) to predicted noise of the same shape.
        schedule: the forward process.
        x0: clean normalised targets (B, ...).
        generator: RNG for steps and noise (reproducible training and resume).
        reduction: "mean" (scalar) or "none" (per-sample (B,) losses, for weighted objectives).
        prediction: "epsilon" or "sample".
    """
    check_prediction(prediction)
    b = x0.shape[0]
    t = torch.randint(0, schedule.num_steps, (b,), generator=generator, device="cpu")
    noise = torch.randn(x0.shape, generator=generator, device="cpu", dtype=x0.dtype)
    t, noise = t.to(x0.device), noise.to(x0.device)
    pred = model(schedule.add_noise(x0, noise, t), t)
    goal = noise if prediction == "epsilon" else x0
    per = F.mse_loss(pred.float(), goal.float(), reduction="none").flatten(1).mean(1)
    return per.mean() if reduction == "mean" else per


class DDIMSampler:
    """Deterministic (eta = 0) or stochastic DDIM over a subset of the training steps.

    All per-step coefficients are precomputed once, so a sampling step is a model call plus a few
    fused tensor ops.

    Args:
        schedule: the training schedule.
        num_inference_steps: K, the number of denoising steps (must divide into T at least once).
        eta: 0 for deterministic DDIM, 1 for DDPM-like ancestral noise.
        prediction: what the model outputs, "epsilon" (noise) or "sample" (x0).
    """

    def __init__(self, schedule: NoiseSchedule, num_inference_steps: int = 10, eta: float = 0.0,
                 prediction: str = "epsilon", clip: float = _CLIP_SAMPLE):
        check_prediction(prediction)
        self.prediction = prediction
        self.clip = float(clip)
        k = int(num_inference_steps)
        if not 1 <= k <= schedule.num_steps:
            raise ValueError(f"DDIM steps must be in 1..{schedule.num_steps}, got {k}")
        if eta < 0:
            raise ValueError(f"DDIM eta must be >= 0, got {eta}")
        self.num_inference_steps = k
        self.eta = float(eta)
        ratio = schedule.num_steps // k
        # diffusers' "leading" spacing: 0, r, 2r, ..., reversed.
        self.timesteps = (torch.arange(k) * ratio).flip(0)
        ab = schedule.alphas_cumprod
        prev = self.timesteps - ratio
        ab_t = ab[self.timesteps]
        ab_prev = torch.where(prev >= 0, ab[prev.clamp(min=0)], torch.ones(()))
        var = (1 - ab_prev) / (1 - ab_t) * (1 - ab_t / ab_prev)
        std = self.eta * var.sqrt()
        # Python floats: scalar-tensor ops on any device without host<->device traffic.
        self._sqrt_ab = ab_t.sqrt().tolist()
        self._sqrt_1m_ab = (1 - ab_t).sqrt().tolist()
        self._sqrt_ab_prev = ab_prev.sqrt().tolist()
        self._dir = (1 - ab_prev - std**2).clamp(min=0).sqrt().tolist()
        self._std = std.tolist()

    def step(
        self,
        i: int,
        x: torch.Tensor,
        eps: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """One DDIM update from step index ``i`` (0 = noisiest) given the model output ``eps``
        (predicted noise, or predicted x0 for sample prediction)."""
        if self.prediction == "sample":
            x0 = eps.clamp(-self.clip, self.clip)
        else:
            x0 = ((x - self._sqrt_1m_ab[i] * eps) / self._sqrt_ab[i]).clamp(-self.clip, self.clip)
        # The noise direction re-derived from the clipped x0 (diffusers' use_clipped_model_output).
        eps = (x - self._sqrt_ab[i] * x0) / self._sqrt_1m_ab[i]
        out = self._sqrt_ab_prev[i] * x0 + self._dir[i] * eps
        if self.eta > 0:
            noise = torch.randn(x.shape, generator=generator, dtype=x.dtype, device="cpu")
            out = out + self._std[i] * noise.to(x.device)
        return out

    def sample(
        self,
        denoise: Callable[[int, torch.Tensor], torch.Tensor],
        shape: tuple[int, ...],
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        x_init: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Runs the reverse process from Gaussian noise.

        Args:
            denoise: ``denoise(i, x)`` returns the predicted noise at step index ``i`` (the
                model step is ``self.timesteps[i]``).
            shape: sample shape, e.g. (B, Tp, action_dim).
            generator: RNG for the initial noise (and per-step noise when eta > 0).
            device: where sampling runs.
            x_init: optional initial noise instead of drawing it.
        """
        if x_init is None:
            x = torch.randn(shape, generator=generator, device="cpu").to(device)
        else:
            x = x_init.to(device)
        for i in range(self.num_inference_steps):
            x = self.step(i, x, denoise(i, x), generator)
        return x
