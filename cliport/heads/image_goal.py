"""Image-goal heads (REFERENCE A.13): the goal is a goal image ``[B, 6, H, W]``, not language.

* ``attention_image_goal``: the padded current and goal images (raw: color 0-255, height in
  metres) are multiplied element-wise before the pick FCN.
* ``transport_image_goal``: a third FCN (the goal network) is shared between the full padded
  goal image and its rotated crops around the same pivot; its features are *added* to the key
  features and to the query kernels before the correlation.

Both default to ``output_fusion: null``: the image-goal Transporter is single-stream. That is
the only option they declare; the others are their parent's (the registry reads the parent's
schema through ``**options``, see :mod:`cliport.registry`).
"""
from __future__ import annotations

from typing import Annotated, ClassVar

import torch

from cliport.heads.attention import Attention
from cliport.heads.transport import Transport
from cliport.registry import HEADS, Child
from cliport.streams.fcn import build_fcn

__all__ = ["AttentionImageGoal", "TransportImageGoal"]


def _goal_image(goal, image: torch.Tensor, where: str) -> torch.Tensor:
    if not torch.is_tensor(goal):
        raise ValueError(f"{where}: the goal must be a goal image tensor [B, C, H, W], got {type(goal).__name__}")
    if goal.shape != image.shape:
        raise ValueError(f"{where}: goal image {tuple(goal.shape)} does not match the image {tuple(image.shape)}")
    return goal.to(device=image.device, dtype=image.dtype)


@HEADS.register("attention_image_goal")
class AttentionImageGoal(Attention):
    """Pick head on ``image * goal_image`` (element-wise, raw values, zero padded)."""

    goal_image: ClassVar[bool] = True

    def __init__(self, *, output_fusion: Annotated[dict | None, Child("fusions")] = None, **options):
        super().__init__(output_fusion=output_fusion, **options)

    def _input(self, image, goal):
        # zero padding commutes with the element-wise product, so multiplying first is the same
        return image * _goal_image(goal, image, "attention_image_goal")

    def _lang(self, goal):
        return None


@HEADS.register("transport_image_goal")
class TransportImageGoal(Transport):
    """Place head whose key and query features are summed with a shared goal network's features."""

    goal_image: ClassVar[bool] = True

    def __init__(self, *, output_fusion: Annotated[dict | None, Child("fusions")] = None, **options):
        super().__init__(output_fusion=output_fusion, **options)

    def _build(self, streams, in_channels, output_fusion) -> None:
        super()._build(streams, in_channels, output_fusion)
        self.goal_net = build_fcn(streams, "goal_net", in_channels=in_channels, out_channels=self.kernel_dim,
                                  output_fusion=output_fusion)

    def features(self, image, goal, pivot):
        goal = _goal_image(goal, image, "transport_image_goal")
        key = self.key(self.pad_image(image)) + self.goal_net(self.pad_image(goal))
        kernels = self.query_kernels(self.query, image, pivot) + self.query_kernels(self.goal_net, goal, pivot)
        return key, kernels
