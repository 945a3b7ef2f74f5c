"""Spatial streams: the Transporter ResNets over the raw RGB-D input ('transporter' normalisation).

* ``resnet43_8s``: the original Transporter FCN (stride 8 bottleneck, no laterals).
* ``resnet45_10s``: CLIPort's spatial stream, with 6 lateral outputs for the semantic stream.
* ``resnet_lang``: the one-stream language Transporter (ResNet43_8s with three language fusions).

Every stream: ``forward(x [N, in, H, W], lang=None, laterals=None) -> (out [N, out, H, W], laterals_out)``.
"""
from __future__ import annotations

from typing import Annotated, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cliport.features import TextFeatures
from cliport.registry import DERIVED, FUSIONS, STREAMS, TEXT_ENCODERS, Child, SpecError, current_path, join_path
from cliport.streams.blocks import ConvBlock, IdentityBlock, Normalize, Upsample2x

__all__ = ["Stream", "ResNet43_8s", "ResNet45_10s", "ResNetLang", "encode_language"]


class Stream(nn.Module):
    """Shared attributes of every stream (see docs/architecture.md, "Stream")."""

    #: channels of the lateral maps this stream produces, in order ([] if none)
    lateral_channels: list[int] = []
    #: whether the stream reads the instruction strings
    uses_language: bool = False
    #: whether the stream can consume a spatial stream's laterals
    takes_laterals: bool = False

    def _check_input(self, x: torch.Tensor, laterals) -> None:
        if x.dim() != 4:
            raise ValueError(f"{type(self).__name__}: expected x [N, C, H, W], got shape {tuple(x.shape)}")
        if laterals is not None and not self.takes_laterals:
            raise ValueError(f"{type(self).__name__}: this stream was built without laterals but was given some")


def encode_language(text: nn.Module, lang, x: torch.Tensor, owner: str) -> torch.Tensor:
    """The sentence features [B, D] for ``lang`` (a list of B strings, or ready TextFeatures)."""
    if lang is None:
        raise ValueError(f"{owner}: this stream is conditioned on language; pass lang (a list of instruction strings)")
    if isinstance(lang, str):
        raise TypeError(f"{owner}: lang must be a list of strings, got a single string")
    feats = lang if isinstance(lang, TextFeatures) else text.encode(list(lang))
    sentence = feats.sentence
    if x.shape[0] % sentence.shape[0]:
        raise ValueError(
            f"{owner}: batch of {x.shape[0]} rows is not a multiple of the {sentence.shape[0]} instructions"
        )
    return sentence.to(device=x.device)


def _stage(in_planes: int, filters: Sequence[int], stride: int, batchnorm: bool,
           final_relu: bool = True) -> list[nn.Module]:
    return [
        ConvBlock(in_planes, list(filters), stride=stride, final_relu=final_relu, batchnorm=batchnorm),
        IdentityBlock(filters[2], list(filters), final_relu=final_relu, batchnorm=batchnorm),
    ]


def _stem(in_channels: int, batchnorm: bool) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, 64, kernel_size=3, stride=1, padding=1),
        nn.BatchNorm2d(64) if batchnorm else nn.Identity(),
        nn.ReLU(inplace=True),
    )


class _ResNet43Parts(Stream):
    """The ResNet43_8s topology split where the one-stream language model fuses language."""

    def __init__(self, in_channels: int, out_channels: int, batchnorm: bool):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.normalize = Normalize("transporter", in_channels)
        bn = batchnorm
        # encoder: 64 @ H -> 512 @ H/8
        self.encoder = nn.Sequential(
            _stem(in_channels, bn),
            *_stage(64, [64, 64, 64], 1, bn),
            *_stage(64, [128, 128, 128], 2, bn),
            *_stage(128, [256, 256, 256], 2, bn),
            *_stage(256, [512, 512, 512], 2, bn),
        )
        self.decoder1 = nn.Sequential(*_stage(512, [256, 256, 256], 1, bn), Upsample2x())  # 256 @ H/4
        self.decoder2 = nn.Sequential(*_stage(256, [128, 128, 128], 1, bn), Upsample2x())  # 128 @ H/2
        self.decoder3 = nn.Sequential(*_stage(128, [64, 64, 64], 1, bn), Upsample2x())  # 64 @ H
        self.head = nn.Sequential(*_stage(64, [16, 16, out_channels], 1, bn, final_relu=False))

    @staticmethod
    def _match(x: torch.Tensor, size) -> torch.Tensor:
        # Inputs whose sides are not multiples of 8 come back larger from the decoder; the
        # original only ran on multiples of 8. Resize back to the input grid in that case.
        if x.shape[-2:] != size:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        return x


@STREAMS.register("resnet43_8s")
class ResNet43_8s(_ResNet43Parts):
    """Transporter ResNet43 (stride 8): ``[N, in, H, W] -> ([N, out, H, W], [])``."""

    def __init__(self, *, in_channels: Annotated[int, DERIVED], out_channels: Annotated[int, DERIVED],
                 batchnorm: bool = False):
        super().__init__(in_channels, out_channels, batchnorm)
        self.lateral_channels = []

    def forward(self, x, lang=None, laterals=None):
        self._check_input(x, laterals)
        h = self.normalize(x)
        h = self.decoder3(self.decoder2(self.decoder1(self.encoder(h))))
        return self._match(self.head(h), x.shape[-2:]), []


@STREAMS.register("resnet_lang")
class ResNetLang(_ResNet43Parts):
    """One-stream language Transporter: ResNet43_8s with language fused at 512 @ H/8 (after the
    encoder), 256 @ H/4 and 128 @ H/2 (after decoder1 and decoder2).

    ``[N, in, H, W]`` and B instructions (N a multiple of B) -> ``([N, out, H, W], [])``.
    """

    uses_language = True

    def __init__(
        self,
        *,
        in_channels: Annotated[int, DERIVED],
        out_channels: Annotated[int, DERIVED],
        text: Annotated[dict, Child("text_encoders")],
        lang_fusion: Annotated[dict, Child("fusions")] = {"type": "mult"},  # noqa: B006 - read only
        batchnorm: bool = False,
    ):
        super().__init__(in_channels, out_channels, batchnorm)
        self.lateral_channels = []
        self.text = TEXT_ENCODERS.build(text, "text")
        dim = self.text.dim
        self.lang_fuse1 = FUSIONS.build(lang_fusion, "lang_fusion", channels=512, vector_dim=dim)
        self.lang_fuse2 = FUSIONS.build(lang_fusion, "lang_fusion", channels=256, vector_dim=dim)
        self.lang_fuse3 = FUSIONS.build(lang_fusion, "lang_fusion", channels=128, vector_dim=dim)
        for f in (self.lang_fuse1, self.lang_fuse2, self.lang_fuse3):
            if f.out_channels != f.channels:
                raise SpecError(
                    join_path(current_path(), "lang_fusion"),
                    f"{lang_fusion.get('type')!r} changes the channel count "
                    f"({f.channels} -> {f.out_channels}); language fusions must keep it",
                )

    def forward(self, x, lang=None, laterals=None):
        self._check_input(x, laterals)
        l = encode_language(self.text, lang, x, "resnet_lang")  # noqa: E741
        h = self.lang_fuse1(self.encoder(self.normalize(x)), l)
        h = self.lang_fuse2(self.decoder1(h), l)
        h = self.lang_fuse3(self.decoder2(h), l)
        return self._match(self.head(self.decoder3(h)), x.shape[-2:]), []


@STREAMS.register("resnet45_10s")
class ResNet45_10s(Stream):
    """CLIPort's spatial stream: ``[N, in, H, W] -> ([N, out, H, W], laterals)``.

    ``laterals`` are the 6 decoder inputs, channels ``[1024, 512, 256, 128, 64, 32]`` at
    ``H/16, H/8, H/4, H/2, H, 2H`` (for H, W multiples of 16).
    """

    lateral_channels = [1024, 512, 256, 128, 64, 32]

    def __init__(self, *, in_channels: Annotated[int, DERIVED], out_channels: Annotated[int, DERIVED],
                 batchnorm: bool = False):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.lateral_channels = list(type(self).lateral_channels)
        self.normalize = Normalize("transporter", in_channels)
        bn = batchnorm
        self.encoder = nn.Sequential(
            _stem(in_channels, bn),
            *_stage(64, [64, 64, 64], 1, bn),
            *_stage(64, [128, 128, 128], 2, bn),
            *_stage(128, [256, 256, 256], 2, bn),
            *_stage(256, [512, 512, 512], 2, bn),
            *_stage(512, [1024, 1024, 1024], 2, bn),
        )
        widths = [1024, 512, 256, 128, 64, 32]
        self.decoder = nn.ModuleList(
            nn.Sequential(*_stage(cin, [cout] * 3, 1, bn), Upsample2x()) for cin, cout in zip(widths, widths[1:])
        )
        self.head = nn.Sequential(*_stage(32, [16, 16, out_channels], 1, bn, final_relu=False))

    def forward(self, x, lang=None, laterals=None):
        self._check_input(x, laterals)
        h = self.encoder(self.normalize(x))
        lats = []
        for layer in self.decoder:
            lats.append(h)
            h = layer(h)
        lats.append(h)
        out = self.head(h)
        out = F.interpolate(out, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return out, lats
