"""A FiLM-conditioned 2-D U-Net denoiser for grid-shaped targets.

``ConditionalUNet2D(sample, timestep, cond) -> noise or sample prediction``,
the 2-D sibling of Diffusion Policy's temporal ``ConditionalUnet1D``: the target
keeps its 2-D structure (a 10 x 14 force grid, an image), and every residual
block is scaled and shifted (FiLM) by an embedding of the diffusion step
concatenated with the global conditioning vector.

Shapes (B = batch):

* sample, output: (B, C, H, W)
* timestep: (B,) int or a scalar
* cond: (B, cond_dim)

Two reshapes make arbitrary grids cheap and legal:

* ``pixel_unshuffle`` (space-to-depth) by ``unshuffle`` folds r x r patches into
  channels, e.g. a 64 x 80 x 3 image becomes 16 x 20 x 48: far cheaper than a
  full-resolution U-Net at the same receptive field;
* the (unshuffled) grid is zero-padded up to a multiple of 2**(levels - 1), so
  that every downsample halves it exactly (10 x 14 -> 12 x 16), and cropped back.

Written small on purpose: at batch 1 a denoiser call is dominated by per-layer
overhead, and DDIM calls it 10 times per sample.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def _groups(channels: int) -> int:
    return math.gcd(8, channels)


class SinusoidalEmbedding(nn.Module):
    """(B,) diffusion steps -> (B, dim) sinusoidal features."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = t.float()[:, None] * self.freqs[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConvBlock2D(nn.Module):
    """Conv 3x3 -> GroupNorm -> Mish. (B, c_in, H, W) -> (B, c_out, H, W)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, padding=1), nn.GroupNorm(_groups(c_out), c_out), nn.Mish()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock2D(nn.Module):
    """Two conv blocks with FiLM in between and a residual connection.

    x (B, c_in, H, W), cond (B, cond_dim) -> (B, c_out, H, W).
    """

    def __init__(self, c_in: int, c_out: int, cond_dim: int):
        super().__init__()
        self.conv1 = ConvBlock2D(c_in, c_out)
        self.conv2 = ConvBlock2D(c_out, c_out)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.conv1(x)
        scale, bias = self.film(cond)[:, :, None, None].chunk(2, dim=1)
        out = self.conv2(out * (1 + scale) + bias)
        return out + self.residual(x)


class ConditionalUNet2D(nn.Module):
    """Denoiser for (B, C, H, W) targets with a (B, cond_dim) conditioning vector."""

    def __init__(self, channels: int, height: int, width: int, cond_dim: int,
                 block_channels: tuple[int, ...] = (64, 128), unshuffle: int = 1,
                 step_embed_dim: int = 64, blocks_per_level: int = 2):
        super().__init__()
        if height % unshuffle or width % unshuffle:
            raise ValueError(f"grid {height}x{width} is not divisible by unshuffle={unshuffle}")
        self.channels, self.height, self.width, self.unshuffle = channels, height, width, unshuffle
        inner_c = channels * unshuffle**2
        inner_h, inner_w = height // unshuffle, width // unshuffle
        multiple = 2 ** (len(block_channels) - 1)
        self.pad_h = math.ceil(inner_h / multiple) * multiple - inner_h
        self.pad_w = math.ceil(inner_w / multiple) * multiple - inner_w

        self.step_embed = nn.Sequential(
            SinusoidalEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim), nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        film_dim = step_embed_dim + cond_dim
        dims = [block_channels[0], *block_channels]
        in_out = list(zip(dims[:-1], dims[1:]))
        self.inp = nn.Conv2d(inner_c, dims[0], 3, padding=1)

        def blocks(c_in: int, c_out: int) -> nn.ModuleList:
            return nn.ModuleList(
                [ConditionalResidualBlock2D(c_in, c_out, film_dim)]
                + [ConditionalResidualBlock2D(c_out, c_out, film_dim)
                   for _ in range(blocks_per_level - 1)]
            )

        self.down = nn.ModuleList([blocks(c_in, c_out) for c_in, c_out in in_out])
        self.downsample = nn.ModuleList([
            nn.Conv2d(c_out, c_out, 3, stride=2, padding=1) for _, c_out in in_out[:-1]
        ] + [nn.Identity()])
        self.mid = blocks(dims[-1], dims[-1])
        self.up = nn.ModuleList([blocks(2 * c_out, c_in) for c_in, c_out in reversed(in_out[1:])])
        self.upsample = nn.ModuleList([
            nn.ConvTranspose2d(c_in, c_in, 4, stride=2, padding=1)
            for c_in, _ in reversed(in_out[1:])
        ])
        self.out = nn.Sequential(ConvBlock2D(dims[0], dims[0]), nn.Conv2d(dims[0], inner_c, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int, cond: torch.Tensor
                ) -> torch.Tensor:
        """sample (B, C, H, W), timestep (B,) or scalar, cond (B, cond_dim) -> (B, C, H, W)."""
        x = F.pixel_unshuffle(sample, self.unshuffle) if self.unshuffle > 1 else sample
        if self.pad_h or self.pad_w:
            x = F.pad(x, (0, self.pad_w, 0, self.pad_h))
        if not torch.is_tensor(timestep):
            timestep = torch.tensor(timestep)
        if timestep.ndim == 0:  # a tensor op, not int(): a traced graph keeps the step an input
            timestep = timestep.to(torch.int64).reshape(1).expand(x.shape[0])
        film = torch.cat([self.step_embed(timestep.to(x.device)), cond], dim=-1)

        x = self.inp(x)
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
        x = self.out(x)

        x = x[:, :, : x.shape[2] - self.pad_h, : x.shape[3] - self.pad_w]
        return F.pixel_shuffle(x, self.unshuffle) if self.unshuffle > 1 else x
