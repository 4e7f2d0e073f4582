"""A FiLM-conditioned temporal 1-D U-Net: the noise predictor of Diffusion Policy.

``ConditionalUNet1D(sample, timestep, global_cond) -> noise or sample prediction``
(Chi et al. 2023, CNN variant). The action sequence is a 1-D signal over time with
``action_dim`` channels; convolutions run along time only.

Shapes (B = batch, T = prediction horizon, A = action_dim):

* sample, output: (B, T, A), time-major and channel-last as in Diffusion Policy's API
  (transposed to (B, A, T) inside);
* timestep: (B,) int, or a scalar (int or 0-d tensor) shared by the batch;
* global_cond: (B, global_cond_dim), e.g. flattened observation features.

Architecture, for ``down_dims = (64, 128, 256)`` and T = 16:

* the diffusion step goes through a sinusoidal embedding and a 2-layer Mish MLP, and is
  concatenated with ``global_cond`` into one FiLM vector;
* every ``ConditionalResidualBlock1D`` is Conv1d-GroupNorm-Mish, a per-channel FiLM
  (scale and bias, both linear in the FiLM vector), Conv1d-GroupNorm-Mish, plus a residual
  (a 1x1 conv where the channel count changes);
* down path: two blocks per level (A -> 64, 128, 256 channels), each level but the last
  followed by a stride-2 Conv1d (T: 16 -> 8 -> 4); the output of each level is kept;
* two mid blocks at 256 channels, T = 4;
* up path, one level per downsample: concatenate the kept output of the matching down
  level, two blocks, then ConvTranspose1d upsampling (T: 4 -> 8 -> 16);
* a final Conv1d-GroupNorm-Mish block and a 1x1 conv back to A channels.

As in the reference design, the full-resolution down level's output is never
concatenated back; the up path starts from the coarsest level. T must be divisible by
2 ** (len(down_dims) - 1).
"""

from __future__ import annotations

import torch
from torch import nn

from tacimag.models.unet2d import SinusoidalEmbedding


class ConvBlock1D(nn.Module):
    """Conv1d (same padding) -> GroupNorm -> Mish. (B, c_in, T) -> (B, c_out, T)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM in between and a residual connection.

    x (B, c_in, T), cond (B, cond_dim) -> (B, c_out, T).
    """

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv1 = ConvBlock1D(c_in, c_out, kernel_size, n_groups)
        self.conv2 = ConvBlock1D(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.conv1(x)
        scale, bias = self.film(cond)[:, :, None].chunk(2, dim=1)  # each (B, c_out, 1)
        out = self.conv2(out * (1 + scale) + bias)
        return out + self.residual(x)


class ConditionalUNet1D(nn.Module):
    """Denoiser for (B, T, action_dim) action sequences given a (B, global_cond_dim) vector."""

    def __init__(self, action_dim: int, global_cond_dim: int,
                 down_dims: tuple[int, ...] = (64, 128, 256), kernel_size: int = 5,
                 n_groups: int = 8, step_embed_dim: int = 128):
        super().__init__()
        if not down_dims:
            raise ValueError("down_dims must name at least one level")
        bad = [c for c in down_dims if c % n_groups]
        if bad:
            raise ValueError(f"channels {bad} are not divisible by n_groups={n_groups}")
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd to keep T, got {kernel_size}")
        self.action_dim, self.global_cond_dim = action_dim, global_cond_dim
        self.down_dims = tuple(down_dims)

        self.step_embed = nn.Sequential(
            SinusoidalEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim), nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        film_dim = step_embed_dim + global_cond_dim
        dims = [action_dim, *down_dims]
        in_out = list(zip(dims[:-1], dims[1:]))

        def blocks(c_in: int, c_out: int) -> nn.ModuleList:
            return nn.ModuleList([
                ConditionalResidualBlock1D(c_in, c_out, film_dim, kernel_size, n_groups),
                ConditionalResidualBlock1D(c_out, c_out, film_dim, kernel_size, n_groups),
            ])

        self.down = nn.ModuleList([blocks(c_in, c_out) for c_in, c_out in in_out])
        self.downsample = nn.ModuleList([
            nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) for _, c_out in in_out[:-1]
        ] + [nn.Identity()])
        self.mid = blocks(dims[-1], dims[-1])
        self.up = nn.ModuleList([blocks(2 * c_out, c_in) for c_in, c_out in reversed(in_out[1:])])
        self.upsample = nn.ModuleList([
            nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)
            for c_in, _ in reversed(in_out[1:])
        ])
        self.out = nn.Sequential(
            ConvBlock1D(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int,
                global_cond: torch.Tensor) -> torch.Tensor:
        """sample (B, T, A), timestep (B,) or scalar, global_cond (B, cond_dim) -> (B, T, A)."""
        batch, horizon, _ = sample.shape
        multiple = 2 ** (len(self.down_dims) - 1)
        if horizon % multiple:
            raise ValueError(f"T={horizon} is not divisible by {multiple} "
                             f"({len(self.down_dims)} levels)")
        if not torch.is_tensor(timestep):
            timestep = torch.tensor(timestep)
        timestep = timestep.to(sample.device).reshape(-1).expand(batch)  # (B,)
        film = torch.cat([self.step_embed(timestep), global_cond], dim=-1)  # (B, film_dim)

        x = sample.transpose(1, 2)  # (B, A, T)
        skips = []
        for level, downsample in zip(self.down, self.downsample):
            for block in level:
                x = block(x, film)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, film)
        for level, upsample in zip(self.up, self.upsample):
            x = torch.cat([x, skips.pop()], dim=1)
            for block in level:
                x = block(x, film)
            x = upsample(x)
        return self.out(x).transpose(1, 2)  # (B, T, A)
