"""Semantic streams over any vision encoder (RGB only, normalised as the encoder expects).

* ``lingunet``: the CLIPort semantic stream (CLIP-LingUNet). The encoder's maps at strides 4, 8,
  16 and 32 (the last map of each stride in the encoder's list, with its channels from
  ``vision.out_channels`` and ``vision.strides``; for RN50 ``layer1..layer4``, ``c1..c4``) feed a
  U-Net decoder conditioned on language at the three stages after the bottleneck, with optional
  skips and optional lateral fusions from a spatial stream. An encoder that lacks one of those
  strides is rejected when the spec is validated, naming the spec path.
  ``text: null`` gives the language-free CLIP-UNet (with or without laterals).
* ``unet_woskip``: the original ``clip_woskip`` decoder (no language, no skips).

Decoder of ``lingunet`` (for RN50, c4 = 2048; L = language fusion, T = lateral fusion):

====  ==========================================  ==============  ==========
step  op                                          channels        resolution
====  ==========================================  ==============  ==========
1     3x3 conv (no bias), ReLU                    c4 -> c4/2      H/32
2     L1                                          c4/2            H/32
3     Up (+ layer3 skip), DoubleConv              -> c4/4         H/16
4     T1 (lat 0), L2                              c4/4            H/16
5     Up (+ layer2 skip)                          -> c4/8         H/8
6     T2 (lat 1), L3                              c4/8            H/8
7     Up (+ layer1 skip)                          -> c4/16        H/4
8     T3 (lat 2)                                  c4/16           H/4
9     ConvBlock + IdentityBlock + up x2, T4       -> 64           H/2
10    ConvBlock + IdentityBlock + up x2, T5       -> 32           H
11    ConvBlock + IdentityBlock + up x2, T6       -> 16           2H
12    1x1 conv (bias)                             16 -> out       2H
13    bilinear resize (align_corners=False)       out             H
====  ==========================================  ==============  ==========

``normalize`` is the one switch for the input statistics: ``encoder`` (default) uses the vision
encoder's own ``mean``/``std`` (open_clip's preprocess config, timm's ``pretrained_cfg``,
torchvision's weights transforms; CLIP's for ``clip_rn50``; CLIP's for an encoder that reports
none, the former default), ``clip`` and ``imagenet`` force those
statistics (``rn50_bert`` uses ``clip``, as the original fed its ImageNet ResNet50).
"""
from __future__ import annotations

from typing import Annotated, Literal

import torch
import torch.nn.functional as F
from torch import nn

from cliport.registry import (
    DERIVED,
    FUSIONS,
    STREAMS,
    TEXT_ENCODERS,
    VISION_ENCODERS,
    Child,
    SpecError,
    current_path,
    join_path,
)
from cliport.streams.blocks import NORMALIZATION, ConvBlock, IdentityBlock, Normalize, Up, Upsample2x
from cliport.streams.spatial import Stream, encode_language

__all__ = ["LingUNet", "UNetWoSkip", "DECODER_STRIDES", "pyramid_levels"]

#: widths of the decoder tail (steps 9-11); they meet ResNet45_10s laterals 3..5 (128, 64, 32)
_TAIL = (64, 32, 16)
#: strides of the encoder maps the LingUNet decoder reads (skips at 4, 8, 16; bottleneck at 32)
DECODER_STRIDES = (4, 8, 16, 32)
#: the layout of encoders that report no strides: [stem, layer1, layer2, layer3, layer4]
_RESNET_STRIDES = (4, 4, 8, 16, 32)

NormalizeChoice = Literal["encoder", "clip", "imagenet"]


def _strides_of(vision: nn.Module, owner: str) -> list[int]:
    channels = getattr(vision, "out_channels", None)
    strides = getattr(vision, "strides", None)
    if channels is None:
        raise ValueError(f"{owner}: the vision encoder must expose out_channels (one entry per feature map)")
    if strides is None:
        if len(channels) != 5:
            raise ValueError(f"{owner}: the vision encoder reports no strides, so it must give the five maps "
                             f"[stem, layer1..layer4] at strides 4, 4, 8, 16, 32; got {len(channels)} out_channels")
        strides = _RESNET_STRIDES
    if len(strides) != len(channels):
        raise ValueError(f"{owner}: the vision encoder reports {len(channels)} out_channels but {len(strides)} strides")
    return [int(s) for s in strides]


def pyramid_levels(strides, needed=DECODER_STRIDES) -> list[int] | None:
    """Index of the last map at each stride in ``needed`` (None if one is missing)."""
    strides = list(strides)
    out = []
    for s in needed:
        if s not in strides:
            return None
        out.append(len(strides) - 1 - strides[::-1].index(s))
    return out


def _levels(vision: nn.Module, owner: str, needed=DECODER_STRIDES) -> tuple[list[int], list[int]]:
    """(indices, channels) of the encoder maps at ``needed`` strides."""
    strides = _strides_of(vision, owner)
    levels = pyramid_levels(strides, needed)
    if levels is None:
        missing = [s for s in needed if s not in strides]
        raise ValueError(f"{owner}: the vision encoder gives maps at strides {strides}; the decoder needs "
                         f"{list(needed)} ({missing} missing)")
    return levels, [int(vision.out_channels[i]) for i in levels]


def _features(vision: nn.Module, rgb: torch.Tensor, owner: str, count: int) -> list[torch.Tensor]:
    feats = vision(rgb)
    if len(feats) != count:
        raise ValueError(f"{owner}: the vision encoder returned {len(feats)} feature maps, its out_channels has {count}")
    return list(feats)


def _normalizer(choice: str, vision: nn.Module, in_channels: int, owner: str) -> Normalize:
    if choice != "encoder":
        return Normalize(choice, in_channels, rgb_only=True)
    mean, std = getattr(vision, "mean", None), getattr(vision, "std", None)
    if mean is None or std is None:
        # an encoder written before encoders reported their statistics: CLIP's, the former default
        return Normalize("clip", in_channels, rgb_only=True)
    norm = Normalize("clip", in_channels, rgb_only=True)
    for dist, (cmean, cstd, _, _) in NORMALIZATION.items():
        if tuple(cmean) == tuple(mean) and tuple(cstd) == tuple(std):
            norm.dist = dist  # the same constants as a named set: the same numbers
            break
    else:
        norm.dist = "encoder"
    norm.mean.copy_(torch.tensor([c * 255.0 for c in mean]).view(1, 3, 1, 1))
    norm.std.copy_(torch.tensor([c * 255.0 for c in std]).view(1, 3, 1, 1))
    return norm


def _check_encoder_strides(node: dict, path: str, needed, owner: str) -> None:
    """SpecError at ``path.vision`` when the encoder spec's maps lack a stride the decoder needs."""
    vision = node.get("vision")
    if not isinstance(vision, dict):
        return
    cls = VISION_ENCODERS.get(vision["type"], join_path(path, "vision"))
    probe = getattr(cls, "spec_strides", None)
    if probe is None:
        return
    strides = probe(vision)
    if strides is None:
        return
    missing = [s for s in needed if s not in strides]
    if missing:
        model = f" (model {vision['model']!r})" if "model" in vision else ""
        raise SpecError(
            join_path(path, "vision"),
            f"vision encoder {vision['type']!r}{model} gives feature maps at strides {list(strides)}, but the "
            f"{owner} decoder needs maps at strides {', '.join(map(str, needed))}: stride "
            f"{', '.join(map(str, missing))} missing; choose other out_indices, another model, or a plain ViT "
            f"(whose tokens go through the feature pyramid)",
        )


def _tail_stage(cin: int, cout: int, batchnorm: bool) -> nn.Sequential:
    return nn.Sequential(
        ConvBlock(cin, [cout] * 3, stride=1, batchnorm=batchnorm),
        IdentityBlock(cout, [cout] * 3, batchnorm=batchnorm),
        Upsample2x(),
    )


@STREAMS.register("lingunet")
class LingUNet(Stream):
    """CLIP-LingUNet (semantic stream). ``[N, in, H, W]`` raw input (only RGB is used), B
    instructions (N a multiple of B) and, when built with ``lateral_channels``, the 6 laterals
    of a spatial stream -> ``([N, out, H, W], [])``.
    """

    takes_laterals = True

    def __init__(
        self,
        *,
        in_channels: Annotated[int, DERIVED],
        out_channels: Annotated[int, DERIVED],
        lateral_channels: Annotated[list[int] | None, DERIVED] = None,
        vision: Annotated[dict, Child("vision_encoders")],
        text: Annotated[dict | None, Child("text_encoders")] = None,
        lang_fusion: Annotated[dict, Child("fusions")] = {"type": "mult"},  # noqa: B006 - read only
        skips: bool = True,
        lateral_fusion: Annotated[dict, Child("fusions")] = {"type": "conv_lat"},  # noqa: B006
        batchnorm: bool = False,
        unet_batchnorm: bool = True,
        normalize: NormalizeChoice = "encoder",
    ):
        super().__init__()
        name = "lingunet"
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.skips = skips
        self.lateral_channels = []
        self.takes_laterals = lateral_channels is not None
        self.normalize = Normalize("clip", in_channels, rgb_only=True)
        self.vision = VISION_ENCODERS.build(vision, "vision")
        self.normalize = _normalizer(normalize, self.vision, in_channels, name)
        self._levels, (c1, c2, c3, c4) = _levels(self.vision, name)
        self._n_maps = len(self.vision.out_channels)
        c = [None, c1, c2, c3, c4]  # the decoder below reads c[1]..c[4] (strides 4, 8, 16, 32)
        self.text = TEXT_ENCODERS.build(text, "text") if text is not None else None
        self.uses_language = self.text is not None

        w0 = max(1, c[4] // 2)
        widths = [max(1, c[4] // 4), max(1, c[4] // 8), max(1, c[4] // 16)]
        self.conv1 = nn.Sequential(nn.Conv2d(c[4], w0, kernel_size=3, padding=1, bias=False), nn.ReLU(inplace=True))
        skip_ch = [c[3], c[2], c[1]] if skips else [0, 0, 0]
        ins = [w0, widths[0], widths[1]]
        self.ups = nn.ModuleList(
            Up(cin + s, cout, batchnorm=unet_batchnorm) for cin, s, cout in zip(ins, skip_ch, widths)
        )
        if self.text is not None:
            dim = self.text.dim
            self.lang_fusions = nn.ModuleList(
                FUSIONS.build(lang_fusion, "lang_fusion", channels=ch, vector_dim=dim) for ch in ins
            )
            for f in self.lang_fusions:
                if f.out_channels != f.channels:
                    raise SpecError(
                        join_path(current_path(), "lang_fusion"),
                        f"{lang_fusion.get('type')!r} changes the channel count "
                        f"({f.channels} -> {f.out_channels}); language fusions must keep it",
                    )
        else:
            self.lang_fusions = None
        tail_in = [widths[2], _TAIL[0], _TAIL[1]]
        self.tail = nn.ModuleList(_tail_stage(cin, cout, batchnorm) for cin, cout in zip(tail_in, _TAIL))
        self.conv2 = nn.Conv2d(_TAIL[2], out_channels, kernel_size=1)

        if lateral_channels is not None:
            lateral_channels = [int(v) for v in lateral_channels]
            if len(lateral_channels) != 6:
                raise SpecError(
                    join_path(current_path(), "lateral_channels"),
                    f"expected 6 lateral channel counts (ResNet45_10s layout), got {lateral_channels}",
                )
            points = widths + list(_TAIL)
            self.lateral_fusions = nn.ModuleList(
                FUSIONS.build(lateral_fusion, "lateral_fusion", channels=ch, lateral_channels=lat)
                for ch, lat in zip(points, lateral_channels)
            )
            for ch, f in zip(points, self.lateral_fusions):
                if getattr(f, "out_channels", ch) != ch:
                    raise SpecError(
                        join_path(current_path(), "lateral_fusion"),
                        f"{lateral_fusion.get('type')!r} changes the channel count "
                        f"({ch} -> {f.out_channels}); lateral fusions must keep it",
                    )
            self.expected_laterals = lateral_channels
        else:
            self.lateral_fusions = None
            self.expected_laterals = None

    @classmethod
    def validate_spec(cls, node: dict, path: str) -> None:
        _check_encoder_strides(node, path, DECODER_STRIDES, "lingunet")

    def _lateral(self, i: int, x: torch.Tensor, laterals) -> torch.Tensor:
        if self.lateral_fusions is None:
            return x
        lat = laterals[i]
        if lat.shape[-2:] != x.shape[-2:]:
            # Only for inputs whose sides are not multiples of 32: align the spatial stream's grid.
            lat = F.interpolate(lat, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self.lateral_fusions[i](x, lat)

    def forward(self, x, lang=None, laterals=None):
        self._check_input(x, laterals)
        if self.lateral_fusions is not None:
            if laterals is None or len(laterals) != 6:
                raise ValueError(
                    "lingunet: built with lateral fusions; pass the 6 laterals of the spatial stream, got "
                    + ("none" if laterals is None else f"{len(laterals)}")
                )
        l = encode_language(self.text, lang, x, "lingunet") if self.text is not None else None  # noqa: E741
        feats = _features(self.vision, self.normalize(x), "lingunet", self._n_maps)
        s4, s8, s16, s32 = (feats[i] for i in self._levels)
        skips = [s16, s8, s4]
        h = self.conv1(s32.to(self.conv1[0].weight.dtype) if not torch.is_autocast_enabled(x.device.type)
                       else s32)
        for i, up in enumerate(self.ups):
            if self.lang_fusions is not None:
                h = self.lang_fusions[i](h, l)
            h = up(h, skips[i]) if self.skips else up(h, None, skips[i].shape[-2:])
            h = self._lateral(i, h, laterals)
        for j, stage in enumerate(self.tail):
            h = self._lateral(3 + j, stage(h), laterals)
        out = self.conv2(h)
        out = F.interpolate(out, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return out, []


@STREAMS.register("unet_woskip")
class UNetWoSkip(Stream):
    """The original ``clip_woskip`` decoder: no language, no skips, no laterals.

    the encoder's stride-32 map (c4 @ H/32; layer4 for RN50) -> 3x3 conv c4 -> c4/2, ReLU, up -> [Conv+Identity] x2 stages to c4/4,
    c4/16, 64, 32 (each followed by up x2) -> 1x1 conv -> resize to H x W.
    """

    def __init__(
        self,
        *,
        in_channels: Annotated[int, DERIVED],
        out_channels: Annotated[int, DERIVED],
        vision: Annotated[dict, Child("vision_encoders")],
        batchnorm: bool = False,
        normalize: NormalizeChoice = "encoder",
    ):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.lateral_channels = []
        self.normalize = Normalize("clip", in_channels, rgb_only=True)
        self.vision = VISION_ENCODERS.build(vision, "vision")
        self.normalize = _normalizer(normalize, self.vision, in_channels, "unet_woskip")
        (self._level,), (c4,) = _levels(self.vision, "unet_woskip", (32,))
        self._n_maps = len(self.vision.out_channels)
        c = [None] * 4 + [c4]
        w0 = max(1, c[4] // 2)
        widths = [max(1, c[4] // 4), max(1, c[4] // 16), 64, 32]
        layers: list[nn.Module] = [
            nn.Conv2d(c[4], w0, kernel_size=3, padding=1, bias=False),
            nn.ReLU(inplace=True),
            Upsample2x(),
        ]
        cin = w0
        for cout in widths:
            layers += [
                ConvBlock(cin, [cout] * 3, batchnorm=batchnorm),
                IdentityBlock(cout, [cout] * 3, batchnorm=batchnorm),
                ConvBlock(cout, [cout] * 3, batchnorm=batchnorm),
                IdentityBlock(cout, [cout] * 3, batchnorm=batchnorm),
                Upsample2x(),
            ]
            cin = cout
        layers.append(nn.Conv2d(cin, out_channels, kernel_size=1))
        self.decoder = nn.Sequential(*layers)

    @classmethod
    def validate_spec(cls, node: dict, path: str) -> None:
        _check_encoder_strides(node, path, (32,), "unet_woskip")

    def forward(self, x, lang=None, laterals=None):
        self._check_input(x, laterals)
        feats = _features(self.vision, self.normalize(x), "unet_woskip", self._n_maps)
        h = feats[self._level]
        if not torch.is_autocast_enabled(x.device.type):
            h = h.to(self.decoder[0].weight.dtype)
        out = self.decoder(h)
        return F.interpolate(out, size=x.shape[-2:], mode="bilinear", align_corners=False), []
