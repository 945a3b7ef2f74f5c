"""Labels, losses and decoding of ``[B, R, H, W]`` affordance logits.

A sample's label is one-hot at ``(rotation_index(theta), u, v)`` over all ``R*H*W`` entries
(the original flattens it in ``(R, H, W)`` order). The loss is the softmax cross-entropy over
those entries, averaged over the batch:

* ``"mean"`` (the original's default): the element-wise ``-label * log_softmax`` averaged over
  the ``R*H*W`` entries, i.e. the true cross-entropy divided by ``R*H*W``;
* ``"sum"``: the true cross-entropy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

__all__ = ["HeadOutput", "Reduction", "instruction", "rotation_indices", "label_indices", "heatmap_cross_entropy",
           "heatmap_softmax", "decode", "HeatmapHead"]

Reduction = Literal["mean", "sum"]


@dataclass
class HeadOutput:
    """What a head predicts: ``pixel [B, 2]`` long ``(u, v)``, ``theta [B]`` radians and
    ``heatmap [B, R, H, W]`` (softmax over all ``R*H*W`` entries of each sample)."""

    pixel: torch.Tensor
    theta: torch.Tensor
    heatmap: torch.Tensor


def instruction(goal):
    """The instructions in a head's ``goal`` (a list of B strings), or None for a goal image or
    no goal. A head passes them on to its FCN, which gives them to the streams that are
    conditioned on language (``streams.fcn``)."""
    return goal if isinstance(goal, (list, tuple)) else None


def rotation_indices(theta: torch.Tensor, n_rotations: int) -> torch.Tensor:
    """``round(theta / (2 pi / k)) mod k`` per sample (long), as ``geometry.rotation_index``."""
    step = 2.0 * math.pi / n_rotations
    return torch.remainder(torch.round(theta.double() / step).long(), n_rotations)


def _check_labels(logits: torch.Tensor, pixel: torch.Tensor, where: str) -> None:
    if logits.dim() != 4:
        raise ValueError(f"{where}: expected logits [B, R, H, W], got {tuple(logits.shape)}")
    b, _, h, w = logits.shape
    if pixel.shape != (b, 2):
        raise ValueError(f"{where}: expected pixels [B, 2] = [{b}, 2], got {tuple(pixel.shape)}")
    u, v = pixel[:, 0], pixel[:, 1]
    if bool(((u < 0) | (u >= h) | (v < 0) | (v >= w)).any()):
        raise ValueError(f"{where}: label pixel outside the {h}x{w} image: {pixel.tolist()}")


def label_indices(logits: torch.Tensor, pixel: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Flat index ``r*H*W + u*W + v`` of each sample's label in its ``R*H*W`` logits."""
    _check_labels(logits, pixel, "label_indices")
    _, r, h, w = logits.shape
    rot = rotation_indices(theta.to(pixel.device), r)
    pixel = pixel.long()
    return rot * (h * w) + pixel[:, 0] * w + pixel[:, 1]


def heatmap_cross_entropy(logits: torch.Tensor, pixel: torch.Tensor, theta: torch.Tensor,
                          reduction: Reduction = "mean") -> torch.Tensor:
    """Cross-entropy of ``logits [B, R, H, W]`` against the one-hot labels; a scalar."""
    target = label_indices(logits, pixel, theta).to(logits.device)
    flat = logits.reshape(logits.shape[0], -1).float()
    per_sample = F.cross_entropy(flat, target, reduction="none")
    if reduction == "mean":
        per_sample = per_sample / flat.shape[1]
    elif reduction != "sum":
        raise ValueError(f"unknown loss_reduction {reduction!r}; valid: 'mean', 'sum'")
    return per_sample.mean()


def heatmap_softmax(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over all ``R*H*W`` entries of each sample, shaped like ``logits``."""
    b = logits.shape[0]
    return torch.softmax(logits.reshape(b, -1).float(), dim=1).view(logits.shape)


def decode(logits: torch.Tensor) -> HeadOutput:
    """Argmax pixel and rotation of ``logits [B, R, H, W]`` and the softmax heatmap."""
    b, r, h, w = logits.shape
    heatmap = heatmap_softmax(logits)
    index = heatmap.reshape(b, -1).argmax(dim=1)
    rot = index // (h * w)
    rest = index % (h * w)
    pixel = torch.stack([rest // w, rest % w], dim=1)
    theta = rot.to(torch.float32) * (2.0 * math.pi / r)
    return HeadOutput(pixel=pixel, theta=theta, heatmap=heatmap)


class HeatmapHead:
    """What the pick (attention) and place (transport) heads share: their forward returns logits
    ``[B, R, H, W]`` over rotations x pixels, trained by :func:`heatmap_cross_entropy` against the
    one-hot label (reduced by the head's ``loss_reduction``) and decoded by :func:`decode`."""

    loss_reduction: Reduction

    def loss_from_logits(self, logits: torch.Tensor, pixel: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        return heatmap_cross_entropy(logits, pixel, theta, self.loss_reduction)

    def loss(self, image, goal, pixel, theta, pivot=None) -> torch.Tensor:
        """Cross-entropy against the one-hot label at ``(rotation_index(theta), u, v)``."""
        return self.loss_from_logits(self(image, goal, pivot), pixel, theta)

    @torch.no_grad()
    def predict(self, image, goal=None, pivot=None) -> HeadOutput:
        return decode(self(image, goal, pivot))
