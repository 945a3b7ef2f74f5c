"""Streams (registry ``streams``) and FCNs (registry ``fcns``).

Spatial: ``resnet43_8s``, ``resnet45_10s``, ``resnet_lang``. Semantic: ``lingunet``,
``unet_woskip``. FCNs: ``one_stream``, ``two_stream`` (built by heads with :func:`build_fcn`).
"""
import cliport.fusion  # noqa: F401  (the fusion ops the streams build)
from cliport.streams.blocks import ConvBlock, DoubleConv, IdentityBlock, Normalize, Up
from cliport.streams.fcn import OneStream, TwoStream, build_fcn
from cliport.streams.semantic import LingUNet, UNetWoSkip
from cliport.streams.spatial import ResNet43_8s, ResNet45_10s, ResNetLang, Stream

__all__ = [
    "ConvBlock",
    "DoubleConv",
    "IdentityBlock",
    "LingUNet",
    "Normalize",
    "OneStream",
    "ResNet43_8s",
    "ResNet45_10s",
    "ResNetLang",
    "Stream",
    "TwoStream",
    "UNetWoSkip",
    "Up",
    "build_fcn",
]
