"""Pick and place heads (registry ``heads``).

Every head has the same interface, which the policy relies on:

* ``forward(image [B,6,H,W], goal=None, pivot=None) -> logits [B, R, H, W]``;
* ``loss(image, goal, pixel [B,2], theta [B], pivot=None) -> scalar``;
* ``predict(image, goal=None, pivot=None) -> HeadOutput(pixel, theta, heatmap)``.

``goal`` is a list of B instructions, a goal image ``[B,6,H,W]`` (image-goal heads) or None;
``pivot`` is the pick pixels ``[B,2]`` for place heads. Entries: ``attention`` (pick),
``transport`` (place), ``attention_image_goal``, ``transport_image_goal``, ``rotator``.
"""
from cliport.heads.attention import Attention, square_padding
from cliport.heads.correlation import correlate, transport_correlation
from cliport.heads.image_goal import AttentionImageGoal, TransportImageGoal
from cliport.heads.losses import HeadOutput, decode, heatmap_cross_entropy, heatmap_softmax, rotation_indices
from cliport.heads.rotation import rotate, rotated_crops, rotation_angles
from cliport.heads.rotator import Rotator
from cliport.heads.transport import Transport

__all__ = [
    "Attention", "Transport", "AttentionImageGoal", "TransportImageGoal", "Rotator", "HeadOutput",
    "correlate", "transport_correlation", "rotate", "rotated_crops", "rotation_angles", "square_padding",
    "heatmap_cross_entropy", "heatmap_softmax", "rotation_indices", "decode",
]
