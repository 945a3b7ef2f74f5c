"""Plain ViTs as multi-scale encoders: chosen blocks' patch tokens -> a simple feature pyramid.

A plain ViT gives every block's tokens at one stride (its patch size). The LingUNet decoder needs
maps at strides 4, 8, 16 and 32, so:

1. the RGB input is resized so that the token grid is ``ceil(H/16) x ceil(W/16)`` (a no-op for
   patch-16 models at the 320x320 padded pick input and the 64x64 place crops; patch-14 models
   such as DINOv2 see a 280x280 image for 320x320), and the position embedding is interpolated
   to that grid (bicubic, as open_clip and timm do; for timm models through timm's own dynamic
   image size support);
2. class and register tokens are dropped (their count is read from the model);
3. the tokens of ``blocks`` (four block indices, one per level, or one index for all levels)
   are reshaped to ``[N, D, H/16, W/16]`` maps and resampled (:class:`SimpleFeaturePyramid`) to
   strides 4, 8, 16 and 32.
"""
from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["SimpleFeaturePyramid", "PYRAMID_STRIDES", "TOKEN_STRIDE", "default_blocks", "check_blocks",
           "vit_input", "make_timm_vit_dynamic", "openclip_vit_tokens"]

PYRAMID_STRIDES = [4, 8, 16, 32]
#: the stride the token grid stands for in the input image
TOKEN_STRIDE = 16

PyramidMode = Literal["deconv", "interpolate"]


def default_blocks(depth: int) -> list[int]:
    """The last block of each quarter of the network: ``[d/4-1, d/2-1, 3d/4-1, d-1]``."""
    return [max(0, (depth * k) // 4 - 1) for k in (1, 2, 3, 4)]


def check_blocks(blocks: list[int] | None, depth: int) -> list[int]:
    """``blocks`` with negative indices resolved; ValueError if out of range or of the wrong count."""
    if blocks is None:
        return default_blocks(depth)
    if len(blocks) not in (1, 4):
        raise ValueError(f"blocks: give 4 block indices (one per pyramid level) or 1, got {blocks}")
    out = []
    for b in blocks:
        i = b + depth if b < 0 else b
        if not 0 <= i < depth:
            raise ValueError(f"blocks: index {b} is outside this model's {depth} blocks")
        out.append(i)
    return out


class SimpleFeaturePyramid(nn.Module):
    """Stride-16 maps -> maps at strides 4, 8, 16, 32 (ViTDet's simple feature pyramid).

    ``deconv`` (trainable): 4 <- two 2x2 transposed convolutions (D -> D/2 -> D/4, GELU between),
    8 <- one (D -> D/2), 16 <- identity, 32 <- 2x2 max pool; channels ``[D/4, D/2, D, D]``.
    ``interpolate`` (no parameters): bilinear x4 and x2, identity, 2x2 average pool; channels
    ``[D, D, D, D]``. With four input maps, level i resamples map i; with one, every level uses it.
    """

    def __init__(self, dim: int, mode: PyramidMode = "deconv"):
        super().__init__()
        self.mode = mode
        self.dim = dim
        if mode == "deconv":
            half, quarter = max(1, dim // 2), max(1, dim // 4)
            self.up4 = nn.Sequential(nn.ConvTranspose2d(dim, half, 2, stride=2), nn.GELU(),
                                     nn.ConvTranspose2d(half, quarter, 2, stride=2))
            self.up2 = nn.ConvTranspose2d(dim, half, 2, stride=2)
            self.out_channels = [quarter, half, dim, dim]
        elif mode == "interpolate":
            self.out_channels = [dim] * 4
        else:
            raise ValueError(f"pyramid: {mode!r} is not one of 'deconv', 'interpolate'")
        self.strides = list(PYRAMID_STRIDES)

    def forward(self, maps: list[torch.Tensor]) -> list[torch.Tensor]:
        pick = (lambda i: maps[i]) if len(maps) == 4 else (lambda i: maps[0])
        if self.mode == "deconv":
            dtype = self.up2.weight.dtype
            m4, m8 = pick(0).to(dtype), pick(1).to(dtype)
            return [self.up4(m4), self.up2(m8), pick(2), F.max_pool2d(pick(3), 2, ceil_mode=True)]
        return [F.interpolate(pick(0), scale_factor=4, mode="bilinear", align_corners=False),
                F.interpolate(pick(1), scale_factor=2, mode="bilinear", align_corners=False),
                pick(2), F.avg_pool2d(pick(3), 2, ceil_mode=True)]


def vit_input(rgb: torch.Tensor, patch: tuple[int, int]) -> torch.Tensor:
    """``rgb`` resized (bilinear) so the token grid is ``ceil(H/16) x ceil(W/16)`` (unchanged if it is)."""
    h, w = rgb.shape[-2:]
    size = (math.ceil(h / TOKEN_STRIDE) * patch[0], math.ceil(w / TOKEN_STRIDE) * patch[1])
    if size == (h, w):
        return rgb
    return F.interpolate(rgb, size=size, mode="bilinear", align_corners=False)


def make_timm_vit_dynamic(model: nn.Module) -> nn.Module:
    """Switch a timm ViT built with a fixed image size to dynamic image sizes (what
    ``dynamic_img_size=True`` at creation does): the patch embedding accepts any size divisible by
    the patch and the position embedding is resampled to the grid on every call."""
    from timm.layers import Format

    model.dynamic_img_size = True
    pe = model.patch_embed
    pe.strict_img_size = False
    pe.flatten = False
    pe.output_fmt = Format.NHWC
    return model


def _in_order(blocks: list[int], run) -> list[torch.Tensor]:
    """``run(sorted distinct blocks)`` (maps in block order) rearranged to follow ``blocks``, which
    may repeat an index or list them in any order."""
    distinct = sorted(set(blocks))
    maps = dict(zip(distinct, run(distinct)))
    return [maps[b] for b in blocks]


def timm_vit_tokens(model: nn.Module, x: torch.Tensor, blocks: list[int]) -> list[torch.Tensor]:
    """Patch-token maps ``[N, D, h, w]`` of ``blocks`` of a (dynamic) timm ViT, prefix tokens dropped."""
    return _in_order(blocks, lambda idx: model.forward_intermediates(x, indices=idx, norm=False, output_fmt="NCHW",
                                                                      intermediates_only=True))


def openclip_vit_tokens(visual: nn.Module, x: torch.Tensor, blocks: list[int]) -> list[torch.Tensor]:
    """Patch-token maps of ``blocks`` of an open_clip ``VisionTransformer`` at any input size: its
    ``_embeds`` with the position embedding interpolated (bicubic) to the input's grid."""
    n = x.shape[0]
    x = visual.conv1(x)  # [N, D, gh, gw]
    gh, gw = x.shape[-2:]
    x = x.reshape(n, x.shape[1], -1).permute(0, 2, 1)
    cls = visual.class_embedding.to(x.dtype).reshape(1, 1, -1).expand(n, -1, -1)
    x = torch.cat([cls, x], dim=1)
    pos = visual.positional_embedding.to(x.dtype)
    side = int(round(math.sqrt(pos.shape[0] - 1)))
    if (gh, gw) != (side, side):
        grid = pos[1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid.float(), size=(gh, gw), mode="bicubic", align_corners=False).to(x.dtype)
        pos = torch.cat([pos[:1], grid.permute(0, 2, 3, 1).reshape(gh * gw, -1)], dim=0)
    x = x + pos
    x = visual.patch_dropout(x)
    x = visual.ln_pre(x)
    inter = _in_order(blocks, lambda idx: visual.transformer.forward_intermediates(x, indices=idx)[1])
    return [t[:, 1:].reshape(n, gh, gw, -1).permute(0, 3, 1, 2).contiguous() for t in inter]
