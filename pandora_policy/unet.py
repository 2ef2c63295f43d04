"""Conditional 1D temporal U-Net with FiLM global conditioning (Diffusion Policy's denoiser).

The network maps a noisy action sequence ``x`` (B, Tp, action_dim), a diffusion step ``k`` (B,)
and a global conditioning vector ``cond`` (B, cond_dim) to the predicted noise (B, Tp, action_dim).
Each residual block applies FiLM: a per-channel scale and bias computed from the concatenation of
the sinusoidal diffusion-step embedding and the encoded conditioning.

Time runs along the convolution axis, so the prediction horizon Tp must be divisible by
``2 ** (len(down_dims) - 1)`` (one stride-2 downsampling between consecutive levels).

For sampling, the FiLM parameters of every block depend only on ``(k, cond)``, never on ``x``;
:meth:`ConditionalUnet1D.film_params` computes them for all DDIM steps in one batched pass so that
the per-step forward (:meth:`ConditionalUnet1D.denoise`) runs convolutions and norms only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

_DEFAULT_GROUPS = 8  # GroupNorm groups, as in Diffusion Policy.
_SINUSOID_MAX_PERIOD = 10000.0  # Transformer positional-encoding base.


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of the (integer) diffusion step, as in DDPM / Transformers."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"step embedding dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(_SINUSOID_MAX_PERIOD) * torch.arange(half) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        """Embeds steps ``k`` (B,) into (B, dim)."""
        arg = k.float()[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, length-preserving."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM (scale, bias) between them and a residual connection."""

    def __init__(
        self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int
    ) -> None:
        super().__init__()
        self.c_out = c_out
        self.conv1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.conv2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        # FiLM: per-channel scale and bias from the conditioning embedding.
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual_conv = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def film(self, cond_emb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(scale, bias), each (B, c_out, 1), from the conditioning embedding (B, cond_dim)."""
        sb = self.cond_encoder(cond_emb)
        scale, bias = sb[:, : self.c_out, None], sb[:, self.c_out :, None]
        return scale, bias

    def apply(self, x: torch.Tensor, scale: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """The block on ``x`` (B, c_in, T) with precomputed FiLM parameters."""
        out = self.conv1(x)
        out = (1 + scale) * out + bias
        out = self.conv2(out)
        return out + self.residual_conv(x)

    def forward(self, x: torch.Tensor, cond_emb: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond_emb)
        return self.apply(x, scale, bias)


class ConditionalUnet1D(nn.Module):
    """Diffusion Policy's conditional U-Net over the time axis of an action sequence.

    Args:
        action_dim: channels of the denoised sequence (45 for RoboPianist).
        cond_dim: size of the flattened global conditioning (observation window).
        down_dims: channels per U-Net level, e.g. (64, 128, 256, 512) or (256, 512, 1024).
        kernel_size: temporal convolution kernel.
        n_groups: GroupNorm groups (every entry of ``down_dims`` must be divisible by it).
        step_embed_dim: diffusion-step embedding size.
        cond_embed_dim: size of the conditioning after its MLP encoder (0: use it raw, as in
            Diffusion Policy; a small MLP compresses the large, sparse goal piano roll).
        local_dim: channels of per-step local conditioning, concatenated to the denoised
            sequence at the input (0: none). Unlike the global conditioning, which FiLM spreads
            over the whole chunk, it stays aligned with the step it describes.
    """

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: Sequence[int] = (64, 128, 256, 512),
        kernel_size: int = 5,
        n_groups: int = _DEFAULT_GROUPS,
        step_embed_dim: int = 128,
        cond_embed_dim: int = 256,
        local_dim: int = 0,
    ) -> None:
        super().__init__()
        self.local_dim = int(local_dim)
        down_dims = tuple(int(d) for d in down_dims)
        if not down_dims:
            raise ValueError("down_dims must not be empty")
        for d in down_dims:
            if d % n_groups:
                raise ValueError(f"down dim {d} is not divisible by GroupNorm groups {n_groups}")
        self.down_dims = down_dims
        self.n_downsamples = len(down_dims) - 1

        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        if cond_embed_dim > 0:
            self.cond_mlp: nn.Module = nn.Sequential(
                nn.Linear(cond_dim, 2 * cond_embed_dim),
                nn.Mish(),
                nn.Linear(2 * cond_embed_dim, cond_embed_dim),
            )
            film_dim = step_embed_dim + cond_embed_dim
        else:
            self.cond_mlp = nn.Identity()
            film_dim = step_embed_dim + cond_dim

        def block(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(c_in, c_out, film_dim, kernel_size, n_groups)

        all_dims = (action_dim + self.local_dim, *down_dims)
        in_out = list(zip(all_dims[:-1], all_dims[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        block(c_in, c_out),
                        block(c_out, c_out),
                        nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        # Every up level upsamples. Diffusion Policy drops the finest level's skip; we feed it to the
        # final block instead: without it the full-resolution signal must squeeze through the
        # downsampled path, and even the identity map (the noise at the last diffusion step) takes
        # ~7x more steps to learn (0.57 vs 0.09 MSE after 300 AdamW steps, dims 64,128).
        for c_in, c_out in reversed(in_out[1:]):
            self.up.append(
                nn.ModuleList(
                    [
                        block(2 * c_out, c_in),
                        block(c_in, c_in),
                        nn.ConvTranspose1d(c_in, c_in, 4, 2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(2 * down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )
        # Blocks in the order `denoise` consumes their FiLM parameters.
        self._blocks: list[ConditionalResidualBlock1D] = []
        for level in self.down:
            self._blocks += [level[0], level[1]]
        self._blocks += [self.mid[0], self.mid[1]]
        for level in self.up:
            self._blocks += [level[0], level[1]]

    def check_horizon(self, horizon: int) -> None:
        """Raises ValueError when ``horizon`` does not survive the downsampling."""
        factor = 2**self.n_downsamples
        if horizon % factor:
            raise ValueError(
                f"prediction horizon {horizon} must be divisible by {factor} "
                f"(2 ** {self.n_downsamples} downsamplings for down_dims {list(self.down_dims)})"
            )

    def encode_cond(self, cond: torch.Tensor) -> torch.Tensor:
        """The conditioning after its MLP encoder, (B, cond_embed_dim)."""
        return self.cond_mlp(cond)

    def film_params(
        self, k: torch.Tensor, cond_enc: torch.Tensor
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """FiLM (scale, bias) for every block, from steps ``k`` (B,) and encoded cond (B, E)."""
        emb = torch.cat([self.step_encoder(k), cond_enc], dim=-1)
        return [b.film(emb) for b in self._blocks]

    def denoise(
        self, x: torch.Tensor, film: Sequence[tuple[torch.Tensor, torch.Tensor]],
        local: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predicts noise for ``x`` (B, Tp, action_dim) given precomputed FiLM parameters and,
        where the net has local conditioning, ``local`` (B, Tp, local_dim)."""
        if self.local_dim:
            if local is None or local.shape[-1] != self.local_dim:
                raise ValueError(f"this U-Net needs local conditioning of {self.local_dim} "
                                 "channels per step")
            x = torch.cat([x, local.to(x.dtype)], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        i = 0
        for b1, b2, downsample in self.down:
            h = b1.apply(h, *film[i])
            h = b2.apply(h, *film[i + 1])
            i += 2
            skips.append(h)
            h = downsample(h)
        for b in self.mid:
            h = b.apply(h, *film[i])
            i += 1
        for b1, b2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = b1.apply(h, *film[i])
            h = b2.apply(h, *film[i + 1])
            i += 2
            h = upsample(h)
        return self.final(torch.cat([h, skips.pop()], dim=1)).transpose(1, 2)

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor,
                local: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted noise (B, Tp, action_dim) for noisy ``x``, steps ``k`` (B,), ``cond`` (B, C)
        and the local conditioning ``local`` (B, Tp, local_dim) where the net has it."""
        self.check_horizon(x.shape[1])
        return self.denoise(x, self.film_params(k, self.encode_cond(cond)), local)
