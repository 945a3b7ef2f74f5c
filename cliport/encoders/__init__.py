"""Pretrained backbones: vision encoders (multi-scale feature maps) and text encoders (sentence
and token features), registered in ``VISION_ENCODERS`` and ``TEXT_ENCODERS``.

Built-in entries: ``clip_rn50`` and ``clip_text`` (open_clip RN50-quickgelu), ``imagenet_rn50``
(torchvision ResNet50), ``distilbert`` (transformers, optional ``cliport[bert]``). Frozen
encoders share one copy of their weights per process (see :mod:`cliport.encoders.shared`).
"""
from cliport.registry import TEXT_ENCODERS, VISION_ENCODERS

from .bert import DistilBert
from .clip import CLIP_MEAN, CLIP_STD, ClipRN50, ClipText
from .imagenet import IMAGENET_MEAN, IMAGENET_STD, ImageNetRN50
from .shared import FrozenHolder, LRUCache, SharedModel, WeightsNotFoundError, live_shared_models, shared_model

__all__ = [
    "VISION_ENCODERS",
    "TEXT_ENCODERS",
    "ClipRN50",
    "ClipText",
    "ImageNetRN50",
    "DistilBert",
    "CLIP_MEAN",
    "CLIP_STD",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "FrozenHolder",
    "SharedModel",
    "LRUCache",
    "WeightsNotFoundError",
    "shared_model",
    "live_shared_models",
]
