"""Fusion operations (registry ``fusions``): ``add``, ``mult``, ``max``, ``concat``, ``conv``,
``conv_lat``, ``deep_conv``, ``film``. See :mod:`cliport.fusion.ops` for the shape contract."""
from cliport.fusion.ops import (
    Fusion,
    FusionAdd,
    FusionConcat,
    FusionConv,
    FusionConvLat,
    FusionDeepConv,
    FusionFiLM,
    FusionMax,
    FusionMult,
    tile_like,
)

__all__ = [
    "Fusion",
    "FusionAdd",
    "FusionConcat",
    "FusionConv",
    "FusionConvLat",
    "FusionDeepConv",
    "FusionFiLM",
    "FusionMax",
    "FusionMult",
    "tile_like",
]
