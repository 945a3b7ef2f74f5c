"""Building blocks of the streams: residual blocks, the U-Net DoubleConv/Up, input normalisation."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "ConvBlock",
    "IdentityBlock",
    "DoubleConv",
    "Up",
    "Normalize",
    "NORMALIZATION",
    "upsample2x",
]


def _norm(channels: int, batchnorm: bool) -> nn.Module:
    return nn.BatchNorm2d(channels) if batchnorm else nn.Identity()


class _Bottleneck(nn.Module):
    """1x1 -> 3x3 (stride here) -> 1x1, no conv biases, BN optional."""

    def __init__(self, in_planes: int, filters, kernel_size: int, stride: int, batchnorm: bool):
        super().__init__()
        f1, f2, f3 = filters
        self.conv1 = nn.Conv2d(in_planes, f1, kernel_size=1, bias=False)
        self.bn1 = _norm(f1, batchnorm)
        self.conv2 = nn.Conv2d(f1, f2, kernel_size=kernel_size, stride=stride, padding=kernel_size // 2, bias=False)
        self.bn2 = _norm(f2, batchnorm)
        self.conv3 = nn.Conv2d(f2, f3, kernel_size=1, bias=False)
        self.bn3 = _norm(f3, batchnorm)

    def main_path(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        return self.bn3(self.conv3(out))


class IdentityBlock(_Bottleneck):
    """Residual block without projection: ``relu?(main(x) + x)``; ``filters[2]`` must equal ``in_planes``.

    Shapes: ``[N, in_planes, H, W] -> [N, in_planes, H, W]`` (stride 1).
    """

    def __init__(self, in_planes: int, filters, kernel_size: int = 3, stride: int = 1,
                 final_relu: bool = True, batchnorm: bool = True):
        super().__init__(in_planes, filters, kernel_size, stride, batchnorm)
        if filters[2] != in_planes:
            raise ValueError(f"IdentityBlock: last filter count {filters[2]} must equal in_planes {in_planes}")
        if stride != 1:
            raise ValueError("IdentityBlock: the shortcut has no projection, so stride must be 1")
        self.final_relu = final_relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.main_path(x) + x
        return F.relu(out) if self.final_relu else out


class ConvBlock(_Bottleneck):
    """Residual block with a 1x1 projection shortcut; the stride sits on the 3x3 conv.

    Shapes: ``[N, in_planes, H, W] -> [N, filters[2], ceil(H/stride), ceil(W/stride)]``.
    """

    def __init__(self, in_planes: int, filters, kernel_size: int = 3, stride: int = 1,
                 final_relu: bool = True, batchnorm: bool = True):
        super().__init__(in_planes, filters, kernel_size, stride, batchnorm)
        self.shortcut = nn.Sequential(
            nn.Conv2d(in_planes, filters[2], kernel_size=1, stride=stride, bias=False),
            _norm(filters[2], batchnorm),
        )
        self.final_relu = final_relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.main_path(x) + self.shortcut(x)
        return F.relu(out) if self.final_relu else out


def upsample2x(x: torch.Tensor) -> torch.Tensor:
    """Bilinear x2 upsampling with ``align_corners=True`` (``nn.UpsamplingBilinear2d(scale_factor=2)``)."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class Upsample2x(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return upsample2x(x)


class DoubleConv(nn.Module):
    """3x3 conv (bias) in->mid, BN, ReLU, 3x3 conv (bias) mid->out, BN, ReLU (BN optional)."""

    def __init__(self, in_channels: int, out_channels: int, mid_channels: int | None = None,
                 batchnorm: bool = True):
        super().__init__()
        mid = out_channels if mid_channels is None else mid_channels
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, mid, kernel_size=3, padding=1),
            _norm(mid, batchnorm),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, out_channels, kernel_size=3, padding=1),
            _norm(out_channels, batchnorm),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Up(nn.Module):
    """U-Net up step: bilinear x2 (align_corners=True), pad to the skip's size, ``[skip; x]``, DoubleConv.

    ``in_channels`` counts the concatenation (skip + x); ``mid = in_channels // 2``. Without a
    skip (``forward(x, None, size)``) the upsampled map is padded to ``size`` (or left at 2x) and
    goes through the DoubleConv alone, so ``in_channels`` is then x's channels.
    """

    def __init__(self, in_channels: int, out_channels: int, batchnorm: bool = True):
        super().__init__()
        self.conv = DoubleConv(in_channels, out_channels, in_channels // 2, batchnorm=batchnorm)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None,
                size: tuple[int, int] | None = None) -> torch.Tensor:
        x = upsample2x(x)
        target = skip.shape[-2:] if skip is not None else size
        if target is not None:
            dy, dx = target[0] - x.shape[-2], target[1] - x.shape[-1]
            if dy or dx:
                x = F.pad(x, [dx // 2, dx - dx // 2, dy // 2, dy - dy // 2])
        if skip is not None:
            x = torch.cat([skip.to(x.dtype), x], dim=1)
        return self.conv(x)


#: Input statistics by name: (color mean, color std, height mean, height std); colour in [0, 1].
NORMALIZATION: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float, float]] = {
    "transporter": ((0.18877631,) * 3, (0.07276466,) * 3, 0.00509261, 0.00903967),
    "clip": (
        (0.48145466, 0.4578275, 0.40821073),
        (0.26862954, 0.26130258, 0.27577711),
        0.00509261,
        0.00903967,
    ),
    "imagenet": ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225), 0.00509261, 0.00903967),
}


class Normalize(nn.Module):
    """Normalise a raw ``[N, C, H, W]`` input: channels 0-2 are colour in 0-255, the rest height
    in metres. Colour becomes ``(c/255 - mean)/std``, height ``(h - hmean)/hstd``.

    ``rgb_only=True`` returns only the three colour channels. The input is never modified.
    """

    def __init__(self, dist: str, in_channels: int, rgb_only: bool = False):
        super().__init__()
        if dist not in NORMALIZATION:
            raise ValueError(f"unknown normalisation {dist!r}; valid: {', '.join(sorted(NORMALIZATION))}")
        if in_channels < 3:
            raise ValueError(f"the input needs at least 3 colour channels, got in_channels={in_channels}")
        cmean, cstd, hmean, hstd = NORMALIZATION[dist]
        n = 3 if rgb_only else in_channels
        mean = torch.tensor([c * 255.0 for c in cmean] + [hmean] * (n - 3))
        std = torch.tensor([c * 255.0 for c in cstd] + [hstd] * (n - 3))
        self.dist = dist
        self.in_channels = in_channels
        self.rgb_only = rgb_only
        self.register_buffer("mean", mean.view(1, n, 1, 1), persistent=False)
        self.register_buffer("std", std.view(1, n, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"expected a raw input [N, {self.in_channels}, H, W], got {tuple(x.shape)}")
        if self.rgb_only:
            x = x[:, :3]
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
