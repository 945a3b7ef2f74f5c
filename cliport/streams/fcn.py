"""Fully convolutional networks (registry ``fcns``) assembled from streams.

* ``one_stream``: a single stream, ``forward(x, lang=None) -> [N, out, H, W]``.
* ``two_stream``: a spatial and a semantic stream (optionally with the spatial stream's laterals
  fed into the semantic decoder) whose outputs are combined by ``output_fusion``.

Heads build these with :func:`build_fcn`.
"""
from __future__ import annotations

from typing import Annotated

import torch
from torch import nn

from cliport.registry import DERIVED, FCNS, FUSIONS, STREAMS, Child, SpecError, current_path, join_path

__all__ = ["OneStream", "TwoStream", "build_fcn"]


def _lang_for(stream: nn.Module, lang):
    # Language reaches only the streams that are conditioned on it; the others ignore it.
    return lang if getattr(stream, "uses_language", False) else None


@FCNS.register("one_stream")
class OneStream(nn.Module):
    """One stream: ``[N, in, H, W]`` (and B instructions if the stream uses language) -> ``[N, out, H, W]``."""

    def __init__(
        self,
        *,
        in_channels: Annotated[int, DERIVED],
        out_channels: Annotated[int, DERIVED],
        net: Annotated[dict, Child("streams")],
    ):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.net = STREAMS.build(net, "net", in_channels=in_channels, out_channels=out_channels)
        self.uses_language = bool(getattr(self.net, "uses_language", False))

    def forward(self, x: torch.Tensor, lang=None) -> torch.Tensor:
        out, _ = self.net(x, _lang_for(self.net, lang))
        return out


@FCNS.register("two_stream")
class TwoStream(nn.Module):
    """Spatial + semantic streams fused: ``output_fusion(spatial(x), semantic(x, lang, laterals))``.

    ``[N, in, H, W]`` -> ``[N, out, H, W]``. With ``laterals`` the spatial stream's lateral maps
    go into the semantic decoder (the semantic stream is built with the spatial stream's
    ``lateral_channels``).
    """

    def __init__(
        self,
        *,
        in_channels: Annotated[int, DERIVED],
        out_channels: Annotated[int, DERIVED],
        output_fusion: Annotated[dict, DERIVED],
        spatial: Annotated[dict, Child("streams")] = {"type": "resnet45_10s"},  # noqa: B006 - read only
        semantic: Annotated[dict, Child("streams")],
        laterals: bool = True,
    ):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.laterals = laterals
        self.spatial = STREAMS.build(spatial, "spatial", in_channels=in_channels, out_channels=out_channels)
        # validate_spec (run by every build before this) has checked that both streams support laterals
        lateral_channels = list(self.spatial.lateral_channels) if laterals else None
        derived = {"in_channels": in_channels, "out_channels": out_channels}
        if not (isinstance(semantic, dict) and semantic.get("type") in STREAMS
                and "lateral_channels" not in STREAMS.options(semantic["type"])):
            derived["lateral_channels"] = lateral_channels
        self.semantic = STREAMS.build(semantic, "semantic", **derived)
        self.fusion = FUSIONS.build(output_fusion, "output_fusion", channels=out_channels)
        if getattr(self.fusion, "out_channels", out_channels) != out_channels:
            raise SpecError(
                join_path(current_path(), "output_fusion"),
                f"{output_fusion.get('type')!r} gives {self.fusion.out_channels} channels, the FCN must output "
                f"{out_channels}",
            )
        self.uses_language = bool(getattr(self.spatial, "uses_language", False) or
                                  getattr(self.semantic, "uses_language", False))

    @classmethod
    def validate_spec(cls, node: dict, path: str) -> None:
        spatial_cls = STREAMS.get(node["spatial"]["type"], join_path(path, "spatial"))
        semantic_cls = STREAMS.get(node["semantic"]["type"], join_path(path, "semantic"))
        where = join_path(path, "laterals")
        if node["laterals"]:
            if not getattr(spatial_cls, "lateral_channels", []):
                raise SpecError(
                    where,
                    f"laterals is true but spatial stream {node['spatial']['type']!r} produces no laterals; "
                    f"use a spatial stream with laterals (e.g. 'resnet45_10s') or set laterals: false",
                )
            if not getattr(semantic_cls, "takes_laterals", False):
                raise SpecError(
                    where,
                    f"laterals is true but semantic stream {node['semantic']['type']!r} takes no laterals; "
                    f"set laterals: false",
                )

    def forward(self, x: torch.Tensor, lang=None) -> torch.Tensor:
        x1, lats = self.spatial(x, _lang_for(self.spatial, lang))
        x2, _ = self.semantic(x, _lang_for(self.semantic, lang), lats if self.laterals else None)
        return self.fusion(x1, x2)


def build_fcn(spec, name: str | None, *, in_channels: int, out_channels: int,
              output_fusion: dict | None = None) -> nn.Module:
    """Build an FCN from its spec node (``one_stream`` or ``two_stream``).

    ``name`` is the option name under which the parent holds the spec (for error paths);
    ``output_fusion`` is the fusion spec a head chooses for two-stream FCNs (passed only to FCN
    types that declare it: ``one_stream`` has none). An already-built module passes through
    unchanged.
    """
    derived = {"in_channels": in_channels, "out_channels": out_channels}
    fcn_type = spec.get("type") if isinstance(spec, dict) else None
    if output_fusion is not None and (fcn_type not in FCNS or "output_fusion" in FCNS.options(fcn_type)):
        derived["output_fusion"] = output_fusion
    return FCNS.build(spec, name, **derived)
