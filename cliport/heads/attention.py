"""Pick head (``attention``, REFERENCE B.1): an FCN over the image padded to a square.

The raw ``[B, 6, H, W]`` image is zero-padded to a square (320x320 for 320x160: 80 columns each
side), optionally rotated ``n_rotations`` times about the padded centre (a batch dimension),
passed through the FCN (1 output channel), rotated back and cropped to ``[B, R, H, W]``.
With ``n_rotations == 1`` (every paper model) the no-op rotation is skipped.

``pad_to_square: false`` (only with ``n_rotations == 1``) runs the FCN on the unpadded image:
half the pixels for 320x160, and the logits then no longer see the original's zero columns, so
the numerics differ from the paper's model. The default, ``true``, pads as the original.
"""
from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import torch
from torch import nn

from cliport.heads.losses import HeatmapHead, Reduction, instruction
from cliport.heads.rotation import rotate, rotation_angles
from cliport.registry import DERIVED, HEADS, Child, Range, SpecError, join_path
from cliport.streams.fcn import build_fcn

__all__ = ["Attention", "HeadKind", "Rotations", "square_padding"]

#: What a head predicts; the policy reads a head class's ``kind`` to check its pick and place slots.
HeadKind = Literal["pick", "place"]
#: The number of discrete rotations of a head.
Rotations = Annotated[int, Range(min=1)]


def square_padding(h: int, w: int) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) zero padding that makes an ``h x w`` image square, split equally."""
    side = max(h, w)
    top, left = (side - h) // 2, (side - w) // 2
    return top, side - h - top, left, side - w - left


@HEADS.register("attention")
class Attention(HeatmapHead, nn.Module):
    """Pick affordances ``[B, R, H, W]`` for an image and an optional language goal."""

    kind: ClassVar[HeadKind] = "pick"
    #: whether the goal is a goal image (the policy's ``goal: image``) rather than language or none
    goal_image: ClassVar[bool] = False

    def __init__(
        self,
        *,
        streams: Annotated[dict, DERIVED],
        in_channels: Annotated[int, DERIVED] = 6,
        n_rotations: Rotations = 1,
        output_fusion: Annotated[dict | None, Child("fusions")] = {"type": "add"},  # noqa: B006 - read only
        pad_to_square: bool = True,
        loss_reduction: Reduction = "mean",
    ):
        super().__init__()
        self.n_rotations = n_rotations
        self.pad_to_square = pad_to_square
        self.loss_reduction = loss_reduction
        self.fcn = build_fcn(streams, "fcn", in_channels=in_channels, out_channels=1, output_fusion=output_fusion)

    @classmethod
    def validate_spec(cls, node: dict, path: str) -> None:
        if not node["pad_to_square"] and node["n_rotations"] > 1:
            raise SpecError(join_path(path, "pad_to_square"),
                            f"false needs n_rotations: 1 (rotations need the square padding), "
                            f"got n_rotations: {node['n_rotations']}")

    def _input(self, image: torch.Tensor, goal) -> torch.Tensor:
        return image

    def _lang(self, goal):
        return instruction(goal)

    def forward(self, image: torch.Tensor, goal=None, pivot=None) -> torch.Tensor:
        """Logits ``[B, R, H, W]``; ``goal`` is B instructions (or None); ``pivot`` is ignored."""
        if image.dim() != 4:
            raise ValueError(f"attention: expected an image batch [B, C, H, W], got {tuple(image.shape)}")
        b, _, h, w = image.shape
        x = self._input(image, goal)
        top, bottom, left, right = square_padding(h, w) if self.pad_to_square else (0, 0, 0, 0)
        x = nn.functional.pad(x, (left, right, top, bottom))
        r = self.n_rotations
        side = x.shape[-1]
        if r == 1:
            logits = self.fcn(x, self._lang(goal))  # [B, 1, S, S] (or [B, 1, H, W] unpadded)
            return logits[:, :, top:top + h, left:left + w]
        center = (side // 2, side // 2)  # the original's pivot: (padded H // 2, padded W // 2)
        angles = rotation_angles(r, device=x.device)
        x = rotate(x.repeat_interleave(r, dim=0), angles, center)  # row b*R + r
        logits = self.fcn(x, self._lang(goal))  # [B*R, 1, S, S]
        logits = rotate(logits, -angles, center).reshape(b, r, side, side)
        return logits[:, :, top:top + h, left:left + w]

    def extra_repr(self) -> str:
        return (f"n_rotations={self.n_rotations}, pad_to_square={self.pad_to_square}, "
                f"loss_reduction={self.loss_reduction!r}")
