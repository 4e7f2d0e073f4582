"""Image encoders shared by stage 1 and stage 2, and their crop augmentation.

Both map a batch of images ``(B, 3, H, W)`` in [-1, 1] to features ``(B, D)``.
No pretrained weights: everything is randomly initialised (the paper's choice),
and nothing is downloaded.

* :class:`ResNet18GN` — ResNet-18 with every BatchNorm replaced by GroupNorm
  (groups = channels // 16, as Diffusion Policy does), global average pool,
  D = 512.
* :class:`SmallConvEncoder` — four stride-2 conv + GroupNorm + ReLU layers:
  ~0.1M parameters, for CPU presets.

Either ends in a *pool* over the last feature map: ``mean`` (global average,
which keeps *what* but throws away *where*) or ``spatial_softmax`` (Diffusion
Policy's keypoint pool, Chi et al. 2023 Sec. IV-B / Levine et al. 2016: the
expected image coordinates of K learned feature maps, which keeps *where*).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _gn(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class _BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _gn(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return F.relu(out + identity)


POOLS = ("mean", "spatial_softmax")


class SpatialSoftmax(nn.Module):
    """Keypoint pool. ``(B, C, h, w) -> (B, 2 * keypoints)``.

    A 1x1 convolution makes ``keypoints`` maps; each is turned into a
    probability over its h x w cells by a softmax, and the pool returns the
    expected (x, y) of every map, in [-1, 1] image coordinates.
    """

    def __init__(self, channels: int, keypoints: int = 32):
        super().__init__()
        self.to_maps = nn.Conv2d(channels, keypoints, 1)
        self.out_dim = 2 * keypoints

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.to_maps(x)  # (B, K, h, w)
        b, k, h, w = maps.shape
        prob = maps.reshape(b, k, h * w).float().softmax(dim=-1).reshape(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device)
        expected_x = (prob.sum(dim=2) * xs).sum(dim=-1)  # (B, K)
        expected_y = (prob.sum(dim=3) * ys).sum(dim=-1)  # (B, K)
        return torch.cat([expected_x, expected_y], dim=-1).to(x.dtype)


class _Pool(nn.Module):
    """``mean`` or ``spatial_softmax`` over a (B, C, h, w) map -> (B, D)."""

    def __init__(self, kind: str, channels: int):
        super().__init__()
        if kind not in POOLS:
            raise ValueError(f"unknown pool {kind!r}; choose one of {POOLS}")
        self.keypoints = SpatialSoftmax(channels) if kind == "spatial_softmax" else None
        self.out_dim = channels if self.keypoints is None else self.keypoints.out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean(dim=(2, 3)) if self.keypoints is None else self.keypoints(x)


class ResNet18GN(nn.Module):
    """ResNet-18 (He et al. 2016) with GroupNorm. ``(B, 3, H, W) -> (B, out_dim)``.

    out_dim is 512 with the ``mean`` pool, 64 (32 keypoints) with ``spatial_softmax``.
    """

    def __init__(self, pool: str = "mean"):
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, 2, 3, bias=False), _gn(64), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        layers, c_in = [], 64
        for c_out, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            layers += [_BasicBlock(c_in, c_out, stride), _BasicBlock(c_out, c_out, 1)]
            c_in = c_out
        self.layers = nn.Sequential(*layers)
        self.pool = _Pool(pool, 512)
        self.out_dim = self.pool.out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(self.layers(self.stem(x)))


class SmallConvEncoder(nn.Module):
    """Four stride-2 convolutions with GroupNorm and ReLU, then a pool and a
    linear layer. ``(B, 3, H, W) -> (B, out_dim)``; ~0.1M parameters.

    The first layer is narrow (16 channels) because at batch 64 and 84 px it
    dominates the cost of a whole stage-1 training step on a CPU.
    """

    def __init__(self, out_dim: int = 128, widths: tuple[int, ...] = (16, 32, 64, 128),
                 pool: str = "mean"):
        super().__init__()
        layers, c_in = [], 3
        for i, c_out in enumerate(widths):
            kernel = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c_out, kernel, 2, kernel // 2), _gn(c_out), nn.ReLU()]
            c_in = c_out
        self.convs = nn.Sequential(*layers)
        self.pool = _Pool(pool, c_in)
        self.proj = nn.Linear(self.pool.out_dim, out_dim)
        self.out_dim = out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.pool(self.convs(x)))


def make_image_encoder(name: str, pool: str = "mean") -> nn.Module:
    """``resnet18`` or ``small``, ending in ``pool`` (``mean`` or ``spatial_softmax``)."""
    if name == "resnet18":
        return ResNet18GN(pool)
    if name == "small":
        return SmallConvEncoder(pool=pool)
    raise ValueError(f"unknown image encoder {name!r}; choose 'resnet18' or 'small'")


def crop_camera(images: torch.Tensor, size: tuple[int, int], train: bool,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """Camera frames ``(B, H, W, 3)`` uint8 -> ``(B, 3, h, w)`` float in [-1, 1],
    random-cropped (training) or centre-cropped (evaluation) to ``size`` = (h, w).

    Each frame of the batch gets its own random offset (``generator`` draws the
    B tops, then the B lefts). The crop is taken from the uint8 frames before
    they become floats: a quarter of the bytes, and plain slices rather than a
    gather (at batch 128 and 64 px, 2.6 ms against 17 ms on 2 cores).
    """
    _, height, width, _ = images.shape
    h, w = size
    if h > height or w > width:
        raise ValueError(f"crop {size} larger than images {(height, width)}")
    if (h, w) == (height, width):
        return uint8_to_unit(images)
    if not train:
        top, left = (height - h) // 2, (width - w) // 2
        return uint8_to_unit(images[:, top : top + h, left : left + w])
    b = images.shape[0]
    tops = torch.randint(0, height - h + 1, (b,), generator=generator).tolist()
    lefts = torch.randint(0, width - w + 1, (b,), generator=generator).tolist()
    crops = [frame[top : top + h, left : left + w]
             for frame, top, left in zip(images, tops, lefts)]
    return uint8_to_unit(torch.stack(crops)).contiguous()


def uint8_to_unit(images: torch.Tensor) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float in [-1, 1]."""
    return images.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
