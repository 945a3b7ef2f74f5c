"""Locator + rotator pick head for parallel grippers (paper appendix, "Pick Rotations").

* The locator is an attention map over pixels (one rotation) for the image and the language.
* The rotator takes ``n_rotations`` rotated ``crop_size`` crops of the observation centred on a
  pixel, with the language, and scores each rotation: the score of rotation ``r`` is its FCN
  output (1 channel) at the crop centre.

``forward`` returns the factorised joint logits ``[B, k, H, W]``:
``locator[u, v] + log_softmax(rotator)[r]``, whose softmax over all ``k*H*W`` entries is
``p_locator(u, v) * p_rotator(r)``; the rotator is evaluated at ``pivot`` when given, else at the
locator's argmax pixel. The loss is the locator cross-entropy (over ``H*W``) plus the rotator
cross-entropy (over ``k``) with the rotator evaluated at the labelled pixel; ``"mean"`` divides
each by its number of classes, as the original's mean reduction does.
"""
from __future__ import annotations

import math
from typing import Annotated, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from cliport.heads.attention import Attention, HeadKind, Rotations
from cliport.heads.losses import HeadOutput, Reduction, heatmap_cross_entropy, heatmap_softmax, instruction, rotation_indices
from cliport.heads.rotation import rotated_crops, rotation_angles
from cliport.heads.transport import CropSize, check_pivot
from cliport.registry import DERIVED, HEADS, Child
from cliport.streams.fcn import build_fcn

__all__ = ["Rotator"]


@HEADS.register("rotator")
class Rotator(nn.Module):
    """Pick pixel from the locator, pick angle from the rotator's k rotated crops at that pixel."""

    kind: ClassVar[HeadKind] = "pick"
    goal_image: ClassVar[bool] = False

    def __init__(
        self,
        *,
        streams: Annotated[dict, DERIVED],
        in_channels: Annotated[int, DERIVED] = 6,
        n_rotations: Rotations = 36,
        crop_size: CropSize = 64,
        output_fusion: Annotated[dict | None, Child("fusions")] = {"type": "add"},  # noqa: B006 - read only
        loss_reduction: Reduction = "mean",
    ):
        super().__init__()
        self.n_rotations = n_rotations
        self.crop_size = crop_size
        self.loss_reduction = loss_reduction
        self.locator = Attention(streams=streams, in_channels=in_channels, n_rotations=1,
                                 output_fusion=output_fusion, loss_reduction=loss_reduction)
        self.rotator = build_fcn(streams, "rotator", in_channels=in_channels, out_channels=1,
                                 output_fusion=output_fusion)

    def rotation_logits(self, image: torch.Tensor, goal, pixel: torch.Tensor) -> torch.Tensor:
        """Scores ``[B, k]`` of the k rotations of the crop centred on ``pixel [B, 2]``."""
        angles = rotation_angles(self.n_rotations, device=image.device)
        crops = rotated_crops(image, pixel.to(image.device), angles, self.crop_size)  # [B*k, C, c, c]
        lang = instruction(goal)
        out = self.rotator(crops, lang)  # [B*k, 1, c, c]
        c = self.crop_size // 2
        return out[:, 0, c, c].reshape(image.shape[0], self.n_rotations)

    def _joint(self, locator: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
        return locator + F.log_softmax(rotation.float(), dim=1)[:, :, None, None].to(locator.dtype)

    def forward(self, image: torch.Tensor, goal=None, pivot=None) -> torch.Tensor:
        """Joint logits ``[B, k, H, W]`` (see the module docstring)."""
        locator = self.locator(image, goal)  # [B, 1, H, W]
        if pivot is None:
            b, _, h, w = locator.shape
            index = locator.detach().reshape(b, -1).argmax(dim=1)
            pivot = torch.stack([index // w, index % w], dim=1)
        else:
            pivot = check_pivot(pivot, image.shape[0], "rotator")
        return self._joint(locator, self.rotation_logits(image, goal, pivot))

    def loss(self, image, goal, pixel, theta, pivot=None) -> torch.Tensor:
        """Locator CE at ``pixel`` plus rotator CE at ``rotation_index(theta)`` for crops at ``pixel``."""
        locator = self.locator(image, goal)
        loc_loss = heatmap_cross_entropy(locator, pixel, torch.zeros_like(theta), self.loss_reduction)
        scores = self.rotation_logits(image, goal, pixel).float()
        target = rotation_indices(theta, self.n_rotations).to(scores.device)
        rot_loss = F.cross_entropy(scores, target, reduction="none")
        if self.loss_reduction == "mean":
            rot_loss = rot_loss / self.n_rotations
        return loc_loss + rot_loss.mean()

    @torch.no_grad()
    def predict(self, image, goal=None, pivot=None) -> HeadOutput:
        locator = self.locator(image, goal)
        b, _, h, w = locator.shape
        index = locator.reshape(b, -1).argmax(dim=1)
        pixel = torch.stack([index // w, index % w], dim=1)
        scores = self.rotation_logits(image, goal, pixel)
        rot = scores.argmax(dim=1)
        theta = rot.to(torch.float32) * (2.0 * math.pi / self.n_rotations)
        return HeadOutput(pixel=pixel, theta=theta, heatmap=heatmap_softmax(self._joint(locator, scores)))

    def extra_repr(self) -> str:
        return f"n_rotations={self.n_rotations}, crop_size={self.crop_size}, loss_reduction={self.loss_reduction!r}"
