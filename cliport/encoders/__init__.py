"""Pretrained backbones: vision encoders (multi-scale feature maps) and text encoders (sentence
and token features), registered in ``VISION_ENCODERS`` and ``TEXT_ENCODERS``.

Any encoder of the field's model libraries, by spec: ``open_clip`` / ``open_clip_text`` (any
open_clip model: ResNet, ConvNeXt and ViT CLIPs, SigLIP, SigLIP 2), ``timm`` (any timm backbone;
plain ViTs through a simple feature pyramid), ``torchvision`` (any torchvision classification
backbone) and ``hf_text`` (any transformers text encoder, pooling by spec). The paper's encoders
keep their names: ``clip_rn50`` and ``clip_text`` (open_clip RN50-quickgelu), ``imagenet_rn50``
(torchvision ResNet50), ``distilbert`` (transformers, optional ``cliport[bert]``). Frozen
encoders share one copy of their weights per process (see :mod:`cliport.encoders.shared`).
"""
from cliport.registry import TEXT_ENCODERS, VISION_ENCODERS

from .bert import DistilBert
from .hf_text import HFText
from .clip import CLIP_MEAN, CLIP_STD, ClipRN50, ClipText
from .imagenet import IMAGENET_MEAN, IMAGENET_STD, ImageNetRN50
from .openclip import OpenClipText, OpenClipVision
from .shared import FrozenHolder, LRUCache, SharedModel, WeightsNotFoundError, live_shared_models, shared_model
from .timm_backbone import TimmVision
from .torchvision_backbone import TorchvisionVision
from .vit import SimpleFeaturePyramid

__all__ = [
    "VISION_ENCODERS",
    "TEXT_ENCODERS",
    "ClipRN50",
    "ClipText",
    "ImageNetRN50",
    "DistilBert",
    "OpenClipVision",
    "OpenClipText",
    "TimmVision",
    "TorchvisionVision",
    "HFText",
    "SimpleFeaturePyramid",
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
