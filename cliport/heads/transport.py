"""Place head (``transport``, REFERENCE B.2): rotated crops around the pick, cross-correlated.

1. Key FCN on the image zero-padded by ``crop_size/2`` -> ``[B, kernel_dim, H+c, W+c]``.
2. The ``n_rotations`` crops of ``crop_size`` centred on the pivot (the pick pixel), rotated by
   ``r * 360/R`` degrees, sampled directly from the image in one ``grid_sample`` call
   (``[B*R, 6, c, c]``, row ``b*R + r``) -> query FCN -> ``[B*R, kernel_dim, c, c]`` kernels.
3. Logits ``[B, R, H, W]``: the cross-correlation of each sample's R kernels with its key
   features (:func:`cliport.heads.correlation.transport_correlation`).

Switches for the original's numerics: ``resample: original`` (its one-pixel resize of the
correlation) and ``rotation: kornia`` (its kornia 0.4.1 crop sampling, up to half a pixel off
the pivot); the defaults are the exact versions.

``query_rotation: features`` is a faster approximation that changes what the model computes:
the query FCN runs once on an upright window around the pivot large enough to hold every
rotated crop (``query_window(crop_size)``: 96 for 64), and its feature map is rotated and
cropped R times instead of the input. The query costs one FCN pass on 96x96 instead of R
passes on 64x64 (16x fewer pixels at R = 36). The FCNs are not rotation-equivariant, so the
kernels differ from the paper's; the default, ``input``, rotates the input as the paper does.
"""
from __future__ import annotations

import math
from typing import Annotated, ClassVar, Literal

import torch
from torch import nn

from cliport.heads.attention import HeadKind, Rotations
from cliport.heads.correlation import transport_correlation
from cliport.heads.losses import HeatmapHead, Reduction, instruction
from cliport.heads.rotation import rotated_crops, rotation_angles
from cliport.registry import DERIVED, HEADS, Child, MultipleOf, Range, SpecError, join_path
from cliport.streams.fcn import build_fcn

__all__ = ["Transport", "CropSize", "check_pivot", "query_window"]

#: The side of the crops around a pixel: the streams downsample it by up to 16.
CropSize = Annotated[int, Range(min=16), MultipleOf(16, reason="the streams downsample by up to 16")]


def query_window(crop_size: int) -> int:
    """Side of the upright window (a multiple of 16) that holds a ``crop_size`` crop centred on
    its centre pixel at every rotation (the corners reach ``(crop_size / 2) * sqrt(2)``)."""
    half = math.ceil((crop_size // 2 + 1) * math.sqrt(2))
    return 16 * math.ceil(2 * half / 16)


def check_pivot(pivot, batch: int, where: str) -> torch.Tensor:
    if pivot is None:
        raise ValueError(f"{where}: a place head needs the pick pixels (pivot [B, 2])")
    pivot = torch.as_tensor(pivot)
    if pivot.shape != (batch, 2):
        raise ValueError(f"{where}: expected pivot [B, 2] = [{batch}, 2], got {tuple(pivot.shape)}")
    return pivot


@HEADS.register("transport")
class Transport(HeatmapHead, nn.Module):
    """Place affordances ``[B, R, H, W]`` given the image, the goal and the pick pixel."""

    kind: ClassVar[HeadKind] = "place"
    goal_image: ClassVar[bool] = False

    def __init__(
        self,
        *,
        streams: Annotated[dict, DERIVED],
        in_channels: Annotated[int, DERIVED] = 6,
        n_rotations: Rotations = 36,
        crop_size: CropSize = 64,
        kernel_dim: Annotated[int, Range(min=1)] = 3,
        output_fusion: Annotated[dict | None, Child("fusions")] = {"type": "conv"},  # noqa: B006 - read only
        correlation: Literal["direct", "fft"] = "direct",
        resample: Literal["exact", "original"] = "exact",
        rotation: Literal["exact", "kornia"] = "exact",
        query_rotation: Literal["input", "features"] = "input",
        loss_reduction: Reduction = "mean",
    ):
        super().__init__()
        self.n_rotations = n_rotations
        self.crop_size = crop_size
        self.pad = crop_size // 2
        self.kernel_dim = kernel_dim
        self.correlation = correlation
        self.resample = resample
        self.rotation = rotation
        self.query_rotation = query_rotation
        self.loss_reduction = loss_reduction
        self._build(streams, in_channels, output_fusion)

    def _build(self, streams, in_channels, output_fusion) -> None:
        self.key = build_fcn(streams, "key", in_channels=in_channels, out_channels=self.kernel_dim,
                             output_fusion=output_fusion)
        self.query = build_fcn(streams, "query", in_channels=in_channels, out_channels=self.kernel_dim,
                               output_fusion=output_fusion)

    @classmethod
    def validate_spec(cls, node: dict, path: str) -> None:
        if node["query_rotation"] == "features" and node["rotation"] == "kornia":
            raise SpecError(join_path(path, "rotation"),
                            "'kornia' reproduces the original's input rotation and needs query_rotation: input, "
                            "got query_rotation: features")

    # -- pieces ----------------------------------------------------------------------------------
    def pad_image(self, image: torch.Tensor) -> torch.Tensor:
        p = self.pad
        return nn.functional.pad(image, (p, p, p, p))

    def crops(self, image: torch.Tensor, pivot: torch.Tensor) -> torch.Tensor:
        """The R rotated crops around each pivot, ``[B*R, C, crop, crop]`` (row ``b*R + r``)."""
        angles = rotation_angles(self.n_rotations, device=image.device)
        kornia_pad = self.pad if self.rotation == "kornia" else None
        return rotated_crops(image, pivot, angles, self.crop_size, kornia_pad=kornia_pad)

    def query_kernels(self, fcn: nn.Module, image: torch.Tensor, pivot: torch.Tensor, lang=None) -> torch.Tensor:
        """The R query kernels ``[B*R, k, crop, crop]`` of ``fcn`` around each pivot (row ``b*R + r``).

        ``input`` (the paper): ``fcn`` on each rotated crop. ``features``: ``fcn`` once on the
        upright :func:`query_window` around the pivot, then its features rotated and cropped.
        """
        if self.query_rotation == "input":
            return fcn(self.crops(image, pivot), lang)
        side = query_window(self.crop_size)
        upright = torch.zeros(1, device=image.device)
        window = rotated_crops(image, pivot, upright, side)  # [B, C, side, side], pivot at side // 2
        feats = fcn(window, lang)  # [B, k, side, side]
        centre = torch.full((image.shape[0], 2), side // 2, device=image.device)
        angles = rotation_angles(self.n_rotations, device=image.device)
        return rotated_crops(feats, centre, angles, self.crop_size)

    def correlate(self, key: torch.Tensor, kernels: torch.Tensor, out_size) -> torch.Tensor:
        return transport_correlation(key, kernels, out_size, pad=self.pad, method=self.correlation,
                                     resample=self.resample)

    def features(self, image: torch.Tensor, goal, pivot: torch.Tensor):
        lang = instruction(goal)
        key = self.key(self.pad_image(image), lang)  # [B, k, H+c, W+c]
        kernels = self.query_kernels(self.query, image, pivot, lang)  # [B*R, k, c, c]
        return key, kernels

    # -- interface -------------------------------------------------------------------------------
    def forward(self, image: torch.Tensor, goal=None, pivot=None) -> torch.Tensor:
        """Logits ``[B, R, H, W]``; ``pivot`` is the pick pixels ``[B, 2]`` (long, ``(u, v)``)."""
        if image.dim() != 4:
            raise ValueError(f"transport: expected an image batch [B, C, H, W], got {tuple(image.shape)}")
        pivot = check_pivot(pivot, image.shape[0], "transport").to(image.device)
        key, kernels = self.features(image, goal, pivot)
        return self.correlate(key, kernels, image.shape[-2:])

    def extra_repr(self) -> str:
        return (f"n_rotations={self.n_rotations}, crop_size={self.crop_size}, kernel_dim={self.kernel_dim}, "
                f"correlation={self.correlation!r}, resample={self.resample!r}, rotation={self.rotation!r}, "
                f"query_rotation={self.query_rotation!r}, "
                f"loss_reduction={self.loss_reduction!r}")
