"""The residual diffusion policy: a conditional U-Net denoiser over action chunks.

The policy predicts a chunk of Tp normalised targets conditioned on the last To observations;
the target is the residual over the IK nominal (``action - action.nominal``) or the absolute
action (ablation). :meth:`DiffusionPolicy.predict` returns un-normalised targets; callers executing
residuals add them to the episode's nominal actions (:class:`pandora_policy.env.ResidualActions`).

Checkpoint files (a run directory): ``model.safetensors`` (weights ``model.*`` and EMA weights
``ema.*``), ``config.json`` (``policy`` and ``train`` sections) and ``normalizer.json``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pandora_data.errors import PandoraError
from pandora_data.schema import ACTION_DIM

from .data import MINMAX, Horizons, Normalizer, pack_local
from .diffusion import DDIMSampler, NoiseSchedule, ddpm_loss
from .unet import ConditionalUnet1D

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
NORMALIZER_FILE = "normalizer.json"
SEED_DOWN_DIMS = (64, 128, 256, 512)  # the seed paper's U-Net
DP_DOWN_DIMS = (256, 512, 1024)  # Diffusion Policy's U-Net


@dataclass
class PolicyConfig:
    """Architecture and diffusion settings (saved in ``config.json``'s ``policy`` section)."""

    n_obs: int = 2
    n_pred: int = 16
    # Steps of each chunk executed before the next is sampled. At temperature 0, re-planning every 2
    # steps instead scored 0.461 against 0.470 per-step F1 on 9 unseen chorales and 0.559 against
    # 0.688 for the demo policy on its own songs, at 4x the DDIM calls (docs/measurements.md).
    n_act: int = 8
    down_dims: tuple[int, ...] = SEED_DOWN_DIMS
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    cond_embed_dim: int = 256
    num_train_steps: int = 100
    ddim_steps: int = 10
    ddim_eta: float = 0.0
    # Scale of the initial DDIM noise in closed-loop rollouts (1: samples of the learnt
    # distribution; 0: the deterministic flow from its centre). Per-step F1 / onset F1 at 1 and 0:
    # 9 unseen chorales 0.440 / 0.546 and 0.470 / 0.614; the demo policy on its own songs 0.634 /
    # 0.682 and 0.688 / 0.716. Sampled residuals sound wrong keys.
    temperature: float = 0.0
    # x0 ("sample") prediction: on CPU schedules (hundreds to a few thousand steps) epsilon
    # prediction has not learnt the residual yet (README, "What to expect": "Choosing the prediction").
    prediction: str = "sample"
    residual: bool = True
    use_fingertips: bool = False
    # Condition on the IK nominal of the observed steps too (the expert's closed-loop correction
    # depends on where the plan wants the joints). Off by default: 5 chorales, 3000 steps, unseen
    # F1 0.433 with it against 0.452 without (docs/measurements.md).
    use_nominal: bool = False
    # The IK nominal of every step of the prediction window as local conditioning: channels beside
    # the denoised chunk, aligned step by step (a linear probe of the residual at step t gains most
    # from the plan at t-1, t and t+1; the global conditioning only sees the observed steps). It
    # fits the training songs better (3000 steps, 5 chorales: loss 0.0067 against 0.0119) and
    # generalises worse: unseen per-step F1 0.472 against 0.494 (5 songs), 0.495 against 0.507
    # (15 songs; docs/measurements.md). Off by default.
    local_nominal: bool = False
    # How residual targets are normalised (:class:`pandora_policy.data.Normalizer`): "minmax" to
    # [-1, 1], or "standard" (mean 0, unit std per dimension: min-max leaves the residual at a std
    # of about 0.1 against the diffusion noise's 1). Standard fits slightly better teacher-forced
    # (unseen R^2 -0.03 -> +0.01) and plays the same: 5 chorales, 3000 steps, unseen per-step F1
    # 0.500 against 0.503 (docs/measurements.md, "Why a learnt residual loses to the nominal").
    target_scaling: str = MINMAX
    action_dim: int = ACTION_DIM
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.down_dims = tuple(int(d) for d in self.down_dims)

    @property
    def horizons(self) -> Horizons:
        return Horizons(self.n_obs, self.n_pred, self.n_act)

    def to_json(self) -> dict:
        d = asdict(self)
        d["down_dims"] = list(self.down_dims)
        return d

    @classmethod
    def from_json(cls, d: dict) -> PolicyConfig:
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})


class DiffusionPolicy(nn.Module):
    """U-Net denoiser + DDPM training loss + DDIM sampling + the data normaliser."""

    def __init__(self, config: PolicyConfig, normalizer: Normalizer) -> None:
        super().__init__()
        if normalizer.residual != config.residual:
            raise ValueError("normaliser and config disagree on residual targets")
        if normalizer.local_nominal != config.local_nominal:
            raise ValueError("normaliser and config disagree on the local nominal conditioning")
        if normalizer.target_scaling != config.target_scaling:
            raise ValueError("normaliser and config disagree on the target scaling")
        self.config = config
        self.normalizer = normalizer
        self.global_dim = config.n_obs * normalizer.obs_dim
        self.local_dim = normalizer.local_dim
        # The flattened conditioning: the observation window, then the local conditioning of
        # the prediction window (:func:`pandora_policy.data.pack_local`).
        self.cond_dim = self.global_dim + config.n_pred * self.local_dim
        self.unet = ConditionalUnet1D(
            config.action_dim,
            self.global_dim,
            config.down_dims,
            config.kernel_size,
            config.n_groups,
            config.step_embed_dim,
            config.cond_embed_dim,
            self.local_dim,
        )
        self.unet.check_horizon(config.n_pred)
        config.horizons  # noqa: B018  (validates To/Tp/Ta)
        self.schedule = NoiseSchedule.cosine(config.num_train_steps)
        self._samplers: dict[tuple[int, float], DDIMSampler] = {}

    def loss(
        self,
        cond: torch.Tensor,
        target: torch.Tensor,
        generator: torch.Generator | None = None,
        reduction: str = "mean",
    ) -> torch.Tensor:
        """DDPM denoising loss (epsilon or x0 target, per the config) on normalised ``target``
        (B, Tp, A) given ``cond`` (B, C)."""
        glob, local = self.split_cond(cond)
        cond_enc = self.unet.encode_cond(glob)

        def model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.unet.denoise(x, self.unet.film_params(t, cond_enc), local)

        return ddpm_loss(model, self.schedule, target, generator, reduction,
                         self.config.prediction)

    def split_cond(self, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(global (B, To*obs_dim), local (B, Tp, local_dim) or None) of packed ``cond``."""
        if cond.shape[-1] != self.cond_dim:
            raise ValueError(f"conditioning has {cond.shape[-1]} values, expected {self.cond_dim}")
        if not self.local_dim:
            return cond, None
        local = cond[:, self.global_dim:].reshape(len(cond), self.config.n_pred, self.local_dim)
        return cond[:, :self.global_dim], local

    def forward(
        self, cond: torch.Tensor, target: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The training loss (so DistributedDataParallel wraps the whole policy)."""
        return self.loss(cond, target, generator)

    def sampler(self, steps: int | None = None, eta: float | None = None) -> DDIMSampler:
        key = (
            int(steps if steps is not None else self.config.ddim_steps),
            float(eta if eta is not None else self.config.ddim_eta),
        )
        if key not in self._samplers:
            self._samplers[key] = DDIMSampler(self.schedule, *key, self.config.prediction,
                                              self.normalizer.target_clip)
        return self._samplers[key]

    @torch.inference_mode()
    def sample_normalized(
        self,
        cond: torch.Tensor,
        steps: int | None = None,
        eta: float | None = None,
        generator: torch.Generator | None = None,
        x_init: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """DDIM samples (B, Tp, A) in normalised units for ``cond`` (B, C)."""
        sampler = self.sampler(steps, eta)
        b = cond.shape[0]
        k = sampler.num_inference_steps
        glob, local = self.split_cond(cond)
        cond_enc = self.unet.encode_cond(glob)
        # FiLM parameters of all K steps in one batched pass: (K*B) rows, then split per step.
        t_all = sampler.timesteps.to(cond.device).repeat_interleave(b)
        film_all = self.unet.film_params(t_all, cond_enc.repeat(k, 1))
        films = [[(s[i * b : (i + 1) * b], o[i * b : (i + 1) * b]) for s, o in film_all]
                 for i in range(k)]
        shape = (b, self.config.n_pred, self.config.action_dim)
        return sampler.sample(
            lambda i, x: self.unet.denoise(x, films[i], local), shape, generator, cond.device,
            x_init
        )

    def cond_from_frames(self, frames: dict[str, np.ndarray],
                         local_frames: dict[str, np.ndarray] | None = None) -> torch.Tensor:
        """Flattened conditioning (1, cond_dim) from the last To raw observation frames and, for
        a policy with local conditioning, the raw frames of the Tp predicted steps
        (``local_frames``: ``action.nominal`` (Tp, 45))."""
        local = None
        if self.local_dim:
            if local_frames is None:
                raise ValueError("this policy needs the nominal of the prediction window")
            local = self.normalizer.local_frames(local_frames)
        c = pack_local(self.normalizer.cond_frames(frames).reshape(-1), local).reshape(1, -1)
        if c.shape[1] != self.cond_dim:
            raise ValueError(f"conditioning has {c.shape[1]} values, expected {self.cond_dim}")
        return torch.from_numpy(c).to(self.device)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def predict(
        self,
        frames: dict[str, np.ndarray],
        steps: int | None = None,
        eta: float | None = None,
        generator: torch.Generator | None = None,
        local_frames: dict[str, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Un-normalised target chunk (Tp, A) from the last To observation frames (and the
        predicted steps' ``local_frames``, see :meth:`cond_from_frames`)."""
        y = self.sample_normalized(self.cond_from_frames(frames, local_frames), steps, eta,
                                   generator)[0]
        return self.normalizer.features["target"].unnormalize(y.float().cpu().numpy())


class EMA:
    """Exponential moving average of weights with diffusers' EMAModel power warm-up.

    decay(step) = clamp(1 - (1 + step / inv_gamma) ** -power, min_decay, max_decay), with
    step = optimisation steps since the first update (decay 0 on the first update, so the EMA
    starts as a copy), exactly as diffusers' ``EMAModel.get_decay``.
    """

    def __init__(
        self,
        model: nn.Module,
        max_decay: float = 0.9999,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        min_decay: float = 0.0,
    ) -> None:
        import copy

        self.module = copy.deepcopy(model).eval().requires_grad_(False)
        self.max_decay, self.power, self.inv_gamma, self.min_decay = (
            max_decay, power, inv_gamma, min_decay
        )
        self.optimization_step = 0

    def decay(self, optimization_step: int) -> float:
        step = max(0, optimization_step - 1)
        if step <= 0:
            return 0.0
        value = 1 - (1 + step / self.inv_gamma) ** -self.power
        return float(min(max(value, self.min_decay), self.max_decay))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.optimization_step += 1
        d = self.decay(self.optimization_step)
        for e, p in zip(self.module.parameters(), model.parameters(), strict=True):
            e.lerp_(p.detach().to(e.dtype), 1 - d)  # e = d*e + (1-d)*p
        for e, b in zip(self.module.buffers(), model.buffers(), strict=True):
            e.copy_(b)


def save_policy(run_dir: str | Path, policy: DiffusionPolicy, ema: nn.Module | None,
                train_config: dict | None = None) -> None:
    """Writes weights (+EMA), config and normaliser into ``run_dir`` (atomically each)."""
    from safetensors.torch import save_file

    from pandora_data.workdir import atomic_path, write_json

    run_dir = Path(run_dir)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    if ema is not None:
        tensors |= {f"ema.{k}": v.detach().cpu().contiguous() for k, v in ema.state_dict().items()}
    with atomic_path(run_dir / WEIGHTS_FILE) as tmp:
        save_file(tensors, str(tmp), metadata={"format": "pandora-policy"})
    write_json(run_dir / CONFIG_FILE, {"policy": policy.config.to_json(),
                                       "train": train_config or {}})
    policy.normalizer.save(run_dir / NORMALIZER_FILE)


def load_policy(
    run_dir: str | Path, use_ema: bool = True, device: str | torch.device = "cpu"
) -> DiffusionPolicy:
    """Loads a policy saved by :func:`save_policy` (EMA weights when present and asked for)."""
    from safetensors.torch import load_file

    run_dir = Path(run_dir)
    for name in (WEIGHTS_FILE, CONFIG_FILE, NORMALIZER_FILE):
        if not (run_dir / name).is_file():
            raise PandoraError(f"{run_dir}: missing {name}; is this a `pandora train` run dir?")
    config = PolicyConfig.from_json(json.loads((run_dir / CONFIG_FILE).read_text())["policy"])
    policy = DiffusionPolicy(config, Normalizer.load(run_dir / NORMALIZER_FILE))
    tensors = load_file(str(run_dir / WEIGHTS_FILE))
    prefix = "ema." if use_ema and any(k.startswith("ema.") for k in tensors) else "model."
    state = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
    policy.load_state_dict(state)
    return policy.to(device).eval()
