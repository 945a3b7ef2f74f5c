"""Blocks, streams and FCNs: shapes at the real sizes, laterals, language, gradients, spec checks."""
from __future__ import annotations

import importlib

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import cliport.streams  # noqa: F401  (registers streams, FCNs and fusions)
from cliport.features import TextFeatures
from cliport.registry import FCNS, STREAMS, TEXT_ENCODERS, VISION_ENCODERS, SpecError
from cliport.streams import ConvBlock, IdentityBlock, Normalize, build_fcn
from cliport.streams.blocks import NORMALIZATION, Up

# --------------------------------------------------------------------------------------------
# Tiny stand-ins for the pretrained encoders, so these tests never load CLIP.

TINY_CHANNELS = [16, 32, 64, 128, 256]


class TinyVision(nn.Module):
    """Frozen multi-scale encoder with the RN50 layout: strides 4, 4, 8, 16, 32."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        c = TINY_CHANNELS
        self.stem = nn.Conv2d(3, c[0], kernel_size=4, stride=4)
        self.layer1 = nn.Conv2d(c[0], c[1], kernel_size=1)
        self.layer2 = nn.Conv2d(c[1], c[2], kernel_size=2, stride=2)
        self.layer3 = nn.Conv2d(c[2], c[3], kernel_size=2, stride=2)
        self.layer4 = nn.Conv2d(c[3], c[4], kernel_size=2, stride=2)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)
                p.requires_grad_(False)
        self.out_channels = list(c)
        self.mean = NORMALIZATION["clip"][0]
        self.std = NORMALIZATION["clip"][1]

    def forward(self, rgb):
        with torch.no_grad():
            s = torch.relu(self.stem(rgb))
            l1 = torch.relu(self.layer1(s))
            l2 = torch.relu(self.layer2(l1))
            l3 = torch.relu(self.layer3(l2))
            l4 = torch.relu(self.layer4(l3))
        return [s, l1, l2, l3, l4]


class TinyText(nn.Module):
    """Deterministic sentence features from the bytes of each string."""

    def __init__(self):
        super().__init__()
        self.dim = 24
        self.token_dim = 24
        g = torch.Generator().manual_seed(1)
        self.register_buffer("table", torch.randn(256, self.dim, generator=g))
        self.calls = 0

    def encode(self, texts):
        self.calls += 1
        rows = [self.table[torch.tensor(list(t.encode()) or [0])].mean(0) for t in texts]
        return TextFeatures(torch.stack(rows))


if "tiny_vision" not in VISION_ENCODERS:
    VISION_ENCODERS.register("tiny_vision")(TinyVision)
if "tiny_text" not in TEXT_ENCODERS:
    TEXT_ENCODERS.register("tiny_text")(TinyText)

VISION = {"type": "tiny_vision"}
TEXT = {"type": "tiny_text"}


def raw_input(n, h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    color = torch.rand(n, 3, h, w, generator=g) * 255
    height = torch.rand(n, 1, h, w, generator=g) * 0.1
    return torch.cat([color, height.expand(-1, 3, -1, -1)], 1)


def stream(spec, out=3, lateral_channels=None):
    derived = {"in_channels": 6, "out_channels": out}
    if lateral_channels is not None:
        derived["lateral_channels"] = lateral_channels
    return STREAMS.build(spec, None, **derived)


def n_params(module):
    return sum(p.numel() for p in module.parameters())


# --------------------------------------------------------------------------------------------
# Blocks


def test_conv_block_stride_on_3x3_and_no_bias():
    block = ConvBlock(8, [4, 6, 10], stride=2, batchnorm=False)
    assert block.conv1.stride == (1, 1) and block.conv2.stride == (2, 2)
    assert block.shortcut[0].stride == (2, 2)
    assert all(m.bias is None for m in block.modules() if isinstance(m, nn.Conv2d))
    assert not any(isinstance(m, nn.BatchNorm2d) for m in block.modules())
    x = torch.randn(2, 8, 9, 12)
    out = block(x)
    assert out.shape == (2, 10, 5, 6)
    assert out.min() >= 0
    main = block.conv3(F.relu(block.conv2(F.relu(block.conv1(x)))))
    torch.testing.assert_close(out, F.relu(main + block.shortcut[0](x)))
    bn = ConvBlock(8, [4, 6, 10], batchnorm=True)
    assert sum(isinstance(m, nn.BatchNorm2d) for m in bn.modules()) == 4


def test_identity_block_residual_and_final_relu():
    block = IdentityBlock(8, [4, 4, 8], final_relu=False, batchnorm=False)
    x = torch.randn(2, 8, 6, 6)
    main = block.conv3(F.relu(block.conv2(F.relu(block.conv1(x)))))
    torch.testing.assert_close(block(x), main + x)
    assert block(x).min() < 0  # no ReLU at the end
    with pytest.raises(ValueError):
        IdentityBlock(8, [4, 4, 6])


def test_up_pads_to_skip_with_extra_pixel_right_bottom():
    up = Up(4 + 4, 5, batchnorm=False)
    x = torch.randn(1, 4, 3, 3)
    skip = torch.randn(1, 4, 7, 8)
    assert up(x, skip).shape == (1, 5, 7, 8)
    assert up.conv.net[0].in_channels == 8 and up.conv.net[0].out_channels == 4  # mid = in // 2
    up_noskip = Up(4, 5, batchnorm=False)
    assert up_noskip(x, None, (7, 8)).shape == (1, 5, 7, 8)
    assert up_noskip(x).shape == (1, 5, 6, 6)
    # the odd row/column of padding goes at the bottom/right (x is upsampled 3x3 -> 6x6, skip is 7x8)
    up.conv = nn.Identity()
    padded = up(torch.ones(1, 4, 3, 3), torch.zeros(1, 4, 7, 8))[0, 4]
    assert padded[:6, 1:7].eq(1).all() and padded[6].eq(0).all()
    assert padded[:, 0].eq(0).all() and padded[:, 7].eq(0).all()


def test_normalize_matches_the_original_statistics_and_copies():
    x = raw_input(2, 4, 5)
    keep = x.clone()
    out = Normalize("transporter", 6)(x)
    torch.testing.assert_close(out[:, :3], (x[:, :3] / 255 - 0.18877631) / 0.07276466)
    torch.testing.assert_close(out[:, 3:], (x[:, 3:] - 0.00509261) / 0.00903967)
    rgb = Normalize("clip", 6, rgb_only=True)(x)
    mean = torch.tensor([0.48145466, 0.4578275, 0.40821073]).view(1, 3, 1, 1)
    std = torch.tensor([0.26862954, 0.26130258, 0.27577711]).view(1, 3, 1, 1)
    assert rgb.shape == (2, 3, 4, 5)
    torch.testing.assert_close(rgb, (x[:, :3] / 255 - mean) / std)
    assert torch.equal(x, keep)


# --------------------------------------------------------------------------------------------
# Spatial streams


def _conv_block_params(cin, f):
    f1, f2, f3 = f
    return cin * f1 + 9 * f1 * f2 + f2 * f3 + cin * f3


def _identity_params(f):
    f1, f2, f3 = f
    return f3 * f1 + 9 * f1 * f2 + f2 * f3


def _stages_params(stages):
    return sum(_conv_block_params(cin, f) + _identity_params(f) for cin, f in stages)


def _resnet43_params(out, cin=6):
    stages = [(64, [64] * 3), (64, [128] * 3), (128, [256] * 3), (256, [512] * 3),
              (512, [256] * 3), (256, [128] * 3), (128, [64] * 3), (64, [16, 16, out])]
    return 9 * cin * 64 + 64 + _stages_params(stages)


def _resnet45_params(out, cin=6):
    widths = [64, 64, 128, 256, 512, 1024, 512, 256, 128, 64, 32]
    stages = [(a, [b] * 3) for a, b in zip(widths, widths[1:])] + [(32, [16, 16, out])]
    return 9 * cin * 64 + 64 + _stages_params(stages)


@pytest.mark.parametrize("out", [1, 3])
def test_parameter_counts(out):
    r43 = stream({"type": "resnet43_8s"}, out)
    r45 = stream({"type": "resnet45_10s"}, out)
    assert n_params(r43) == _resnet43_params(out)
    assert n_params(r45) == _resnet45_params(out)
    expected = {1: (9_823_280, 39_470_608), 3: (9_823_504, 39_470_768)}[out]
    assert (n_params(r43), n_params(r45)) == expected
    assert all(m.bias is not None for m in r43.modules() if isinstance(m, nn.Conv2d) and m.in_channels == 6)


def test_batchnorm_switch():
    plain = stream({"type": "resnet45_10s"})
    bn = stream({"type": "resnet45_10s", "batchnorm": True})
    assert not any(isinstance(m, nn.BatchNorm2d) for m in plain.modules())
    assert sum(isinstance(m, nn.BatchNorm2d) for m in bn.modules()) > 0


# The real input sizes: pick (padded 320x320 and the raw 320x160), transport key (384x224) and
# the 36 rotated query crops (64x64).
SIZES = [((1, 320, 320), 1), ((2, 320, 160), 1), ((1, 384, 224), 3), ((36, 64, 64), 3)]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["resnet43_8s", "resnet45_10s"])
@pytest.mark.parametrize("size,out", SIZES)
def test_spatial_shapes_full_size(name, size, out):
    net = stream({"type": name}, out)
    n, h, w = size
    with torch.no_grad():
        y, lats = net(raw_input(n, h, w))
    assert y.shape == (n, out, h, w)
    if name == "resnet43_8s":
        assert lats == [] and net.lateral_channels == []
    else:
        assert [t.shape for t in lats] == [
            (n, c, h * s // 16, w * s // 16) for c, s in zip([1024, 512, 256, 128, 64, 32], [1, 2, 4, 8, 16, 32])
        ]


def test_resnet45_laterals_at_pick_size():
    net = stream({"type": "resnet45_10s"}, 1)
    assert net.lateral_channels == [1024, 512, 256, 128, 64, 32]
    # known before building: two_stream's spec validation reads it from the registered class
    assert STREAMS.get("resnet45_10s").lateral_channels == [1024, 512, 256, 128, 64, 32]
    with torch.no_grad():
        y, lats = net(raw_input(1, 320, 160))
    assert y.shape == (1, 1, 320, 160)
    res = [(20, 10), (40, 20), (80, 40), (160, 80), (320, 160), (640, 320)]
    assert [(t.shape[1], tuple(t.shape[-2:])) for t in lats] == list(zip(net.lateral_channels, res))


def test_spatial_normalises_its_own_input():
    net = stream({"type": "resnet43_8s"}, 1).eval()
    x = raw_input(1, 32, 32)
    keep = x.clone()
    with torch.no_grad():
        y, _ = net(x)
        inner = net.head(net.decoder3(net.decoder2(net.decoder1(net.encoder(Normalize("transporter", 6)(x))))))
    torch.testing.assert_close(y, inner)
    assert torch.equal(x, keep)


def test_resnet_lang_shapes_language_and_rotations():
    net = stream({"type": "resnet_lang", "text": TEXT}, 3)
    assert net.uses_language and not net.takes_laterals and net.lateral_channels == []
    assert [f.channels for f in (net.lang_fuse1, net.lang_fuse2, net.lang_fuse3)] == [512, 256, 128]
    assert net.lang_fuse1.proj.in_features == 24
    b, r = 2, 2
    x = raw_input(b * r, 32, 32)
    lang = ["pick the red block", "put the blue ring in the bowl"]
    y, _ = net(x, lang)
    assert y.shape == (b * r, 3, 32, 32)
    # row b*R + r is conditioned on instruction b
    with torch.no_grad():
        y1, _ = net(x[r:], lang[1:])
        swapped, _ = net(x[:r], lang[1:])
    torch.testing.assert_close(y[r:].detach(), y1, atol=1e-4, rtol=1e-4)
    assert not torch.allclose(y[:r].detach(), swapped)
    with pytest.raises(ValueError, match="language"):
        net(x)


# --------------------------------------------------------------------------------------------
# Semantic streams


def test_lingunet_sizes_from_the_encoder():
    net = stream({"type": "lingunet", "vision": VISION, "text": TEXT}, 1, [1024, 512, 256, 128, 64, 32])
    assert net.conv1[0].in_channels == 256 and net.conv1[0].out_channels == 128
    assert [f.channels for f in net.lang_fusions] == [128, 64, 32]
    assert [f.proj.in_features for f in net.lang_fusions] == [24, 24, 24]
    assert [(f.channels, f.lateral_channels) for f in net.lateral_fusions] == [
        (64, 1024), (32, 512), (16, 256), (64, 128), (32, 64), (16, 32)]
    # skip concatenations: [layer3; x], [layer2; x], [layer1; x]
    assert [u.conv.net[0].in_channels for u in net.ups] == [128 + 128, 64 + 64, 32 + 32]
    # the decoder's own layers train; the frozen encoder's weights stay out of the trainable set
    trainable = {name for name, p in net.named_parameters() if p.requires_grad}
    own = {name for name, _ in net.named_parameters() if not name.startswith("vision.")}
    assert own and trainable == own
    assert net.uses_language and net.takes_laterals and net.lateral_channels == []


def test_lingunet_rn50_channel_table():
    # With the RN50 channel counts the decoder matches the original's table (conv1 2048 -> 1024,
    # fusions at 1024/512/256, lateral fusions 1536->512 ... 48->16).
    class RN50Channels(TinyVision):
        def __init__(self):
            nn.Module.__init__(self)
            self.out_channels = [64, 256, 512, 1024, 2048]

    if "rn50_channels_test" not in VISION_ENCODERS:
        VISION_ENCODERS.register("rn50_channels_test")(RN50Channels)
    net = stream({"type": "lingunet", "vision": {"type": "rn50_channels_test"}, "text": TEXT}, 3,
                 [1024, 512, 256, 128, 64, 32])
    assert (net.conv1[0].in_channels, net.conv1[0].out_channels) == (2048, 1024)
    assert [f.channels for f in net.lang_fusions] == [1024, 512, 256]
    assert [(u.conv.net[0].in_channels, u.conv.net[0].out_channels, u.conv.net[3].out_channels)
            for u in net.ups] == [(2048, 1024, 512), (1024, 512, 256), (512, 256, 128)]
    assert [f.conv.in_channels for f in net.lateral_fusions] == [1536, 768, 384, 192, 96, 48]
    assert [f.conv.out_channels for f in net.lateral_fusions] == [512, 256, 128, 64, 32, 16]
    assert isinstance(net.ups[0].conv.net[1], nn.BatchNorm2d)  # unet_batchnorm default on
    off = stream({"type": "lingunet", "vision": {"type": "rn50_channels_test"}, "unet_batchnorm": False}, 3)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in off.modules())
    assert off.lang_fusions is None and not off.uses_language


LINGUNET_VARIANTS = {
    "lingunet_lat": ({"type": "lingunet", "vision": VISION, "text": TEXT}, True),
    "lingunet": ({"type": "lingunet", "vision": VISION, "text": TEXT}, False),
    "unet_lat": ({"type": "lingunet", "vision": VISION}, True),
    "unet": ({"type": "lingunet", "vision": VISION}, False),
    "lingunet_noskip_lat": ({"type": "lingunet", "vision": VISION, "text": TEXT, "skips": False}, True),
    "film_lat": ({"type": "lingunet", "vision": VISION, "text": TEXT, "lang_fusion": {"type": "film"}}, True),
    "woskip": ({"type": "unet_woskip", "vision": VISION}, False),
}


# Every size for the CLIPort semantic stream and the woskip decoder; one size each for the others.
SEMANTIC_CASES = [(v, s, o) for v in ("lingunet_lat", "woskip") for s, o in SIZES] + [
    ("lingunet", *SIZES[3]), ("unet_lat", *SIZES[2]), ("unet", *SIZES[1]),
    ("lingunet_noskip_lat", *SIZES[0]), ("film_lat", *SIZES[3]),
]


@pytest.mark.slow
@pytest.mark.parametrize("variant,size,out", SEMANTIC_CASES)
def test_semantic_shapes_full_size(variant, size, out):
    spec, lat = LINGUNET_VARIANTS[variant]
    n, h, w = size
    x = raw_input(n, h, w)
    lat_channels = [1024, 512, 256, 128, 64, 32]
    net = stream(spec, out, lat_channels if lat else None)
    b = 1 if n in (1, 36) else n
    lang = [f"instruction {i}" for i in range(b)] if net.uses_language else None
    # laterals laid out as ResNet45_10s gives them (checked in test_spatial_shapes_full_size)
    g = torch.Generator().manual_seed(0)
    lats = [torch.randn(n, c, h * s // 16, w * s // 16, generator=g)
            for c, s in zip(lat_channels, [1, 2, 4, 8, 16, 32])] if lat else None
    with torch.no_grad():
        y, extra = net(x, lang, lats)
    assert y.shape == (n, out, h, w) and extra == []


def test_lingunet_without_skips_is_a_real_variant():
    net = stream({"type": "lingunet", "vision": VISION, "text": TEXT, "skips": False}, 3)
    assert [u.conv.net[0].in_channels for u in net.ups] == [128, 64, 32]
    assert len(net.lang_fusions) == 3
    x = raw_input(2, 32, 32)
    y, _ = net(x, ["a", "b"])
    assert y.shape == (2, 3, 32, 32)


def test_lingunet_language_is_interleaved_over_rotations():
    net = stream({"type": "lingunet", "vision": VISION, "text": TEXT}, 3).eval()
    b, r = 2, 3
    x = raw_input(b * r, 32, 32, seed=3)
    lang = ["put the red block in the green bowl", "pack the yellow letter"]
    with torch.no_grad():
        y, _ = net(x, lang)
        second, _ = net(x[r:], lang[1:])
        other, _ = net(x[r:], lang[:1])
    torch.testing.assert_close(y[r:], second, atol=1e-5, rtol=1e-4)
    assert not torch.allclose(second, other)


def test_lingunet_lateral_errors():
    with_lat = stream({"type": "lingunet", "vision": VISION}, 3, [1024, 512, 256, 128, 64, 32])
    x = raw_input(1, 64, 64)
    with pytest.raises(ValueError, match="laterals"):
        with_lat(x)
    without = stream({"type": "lingunet", "vision": VISION}, 3)
    with pytest.raises(ValueError, match="without laterals"):
        without(x, None, [torch.zeros(1)] * 6)
    with pytest.raises(ValueError, match="6 lateral"):
        stream({"type": "lingunet", "vision": VISION}, 3, [32, 16])
    with pytest.raises(ValueError, match="language"):
        stream({"type": "lingunet", "vision": VISION, "text": TEXT}, 3)(x)


def test_imagenet_normalisation_switch():
    clip = stream({"type": "lingunet", "vision": VISION, "normalize": "clip"}, 1)
    imnet = stream({"type": "lingunet", "vision": VISION, "normalize": "imagenet"}, 1)
    assert clip.normalize.dist == "clip" and imnet.normalize.dist == "imagenet"
    with pytest.raises(SpecError, match="normalize"):
        STREAMS.validate({"type": "lingunet", "vision": VISION, "normalize": "franka"}, "semantic")


class StridedVision(nn.Module):
    """An encoder with another layout: maps at strides 2, 4, 8, 16, 32 (timm ResNets, EfficientNets)
    or, with ``drop4``, without the stride-4 map; reports strides at spec time too."""

    def __init__(self, *, drop4: bool = False, scale: float = 1.0):
        super().__init__()
        self.strides = [2, 8, 16, 32] if drop4 else [2, 4, 8, 16, 32]
        self.out_channels = [8, 24, 40, 80, 160][: len(self.strides)] if not drop4 else [8, 40, 80, 160]
        self.mean, self.std = (0.5, 0.5, 0.5), (0.25 * scale, 0.25, 0.25)
        self.proj = nn.ModuleList(nn.Conv2d(3, c, 1) for c in self.out_channels)

    @classmethod
    def spec_strides(cls, node):
        return [2, 8, 16, 32] if node["drop4"] else [2, 4, 8, 16, 32]

    def forward(self, rgb):
        return [conv(F.avg_pool2d(rgb, s)) for conv, s in zip(self.proj, self.strides)]


if "test_strided_vision" not in VISION_ENCODERS:
    VISION_ENCODERS.register("test_strided_vision")(StridedVision)


def test_decoder_sizes_itself_from_strides_and_channels():
    spec = {"type": "lingunet", "vision": {"type": "test_strided_vision"}, "text": TEXT}
    net = stream(spec, 2)
    # the last map at each of strides 4, 8, 16, 32: indices 1..4, channels 24, 40, 80, 160
    assert net._levels == [1, 2, 3, 4]
    assert net.conv1[0].in_channels == 160 and net.conv1[0].out_channels == 80
    assert [up.conv.net[0].in_channels for up in net.ups] == [80 + 80, 40 + 40, 20 + 24]
    x = raw_input(2, 64, 64)
    out, _ = net(x, ["put the red block", "pack the box"])
    assert out.shape == (2, 2, 64, 64)
    out.sum().backward()
    assert net.conv1[0].weight.grad is not None
    woskip = stream({"type": "unet_woskip", "vision": {"type": "test_strided_vision"}}, 1)
    assert woskip.decoder[0].in_channels == 160 and woskip(x)[0].shape == (2, 1, 64, 64)


def test_encoder_without_a_needed_stride_fails_at_spec_validation():
    vision = {"type": "test_strided_vision", "drop4": True}
    with pytest.raises(SpecError) as info:
        STREAMS.validate({"type": "lingunet", "vision": vision}, "streams.semantic")
    assert info.value.path == "streams.semantic.vision"
    assert "strides [2, 8, 16, 32]" in str(info.value) and "stride 4 missing" in str(info.value)
    # unet_woskip reads only the stride-32 map, so the same encoder serves it
    STREAMS.validate({"type": "unet_woskip", "vision": vision}, "streams.semantic")


def test_normalize_encoder_uses_the_encoders_statistics():
    tiny = stream({"type": "lingunet", "vision": VISION}, 1)
    assert tiny.normalize.dist == "clip"  # TinyVision reports CLIP's statistics: the very same numbers
    torch.testing.assert_close(tiny.normalize.mean, stream({"type": "lingunet", "vision": VISION,
                                                            "normalize": "clip"}, 1).normalize.mean, rtol=0, atol=0)
    own = stream({"type": "lingunet", "vision": {"type": "test_strided_vision", "scale": 2.0}}, 1)
    assert own.normalize.dist == "encoder"
    x = raw_input(1, 32, 32)
    torch.testing.assert_close(own.normalize(x), (x[:, :3] / 255 - 0.5) / torch.tensor([0.5, 0.25, 0.25]).view(1, 3, 1, 1))
    forced = stream({"type": "lingunet", "vision": {"type": "test_strided_vision"}, "normalize": "imagenet"}, 1)
    assert forced.normalize.dist == "imagenet"
    assert "normalize" not in {k.split(".")[0] for k in own.state_dict()}  # statistics are not checkpointed


# --------------------------------------------------------------------------------------------
# FCNs


def two_stream_spec(**semantic):
    return {"type": "two_stream", "semantic": {"type": "lingunet", "vision": VISION, "text": TEXT, **semantic}}


def test_two_stream_with_laterals_trains():
    torch.manual_seed(0)  # the weights, not the tests run before in this process, decide the gradients
    fcn = build_fcn(two_stream_spec(), "fcn", in_channels=6, out_channels=3, output_fusion={"type": "conv"})
    assert fcn.uses_language and fcn.laterals
    assert fcn.semantic.expected_laterals == [1024, 512, 256, 128, 64, 32]
    b, r = 1, 2
    x = raw_input(b * r, 32, 32)
    y = fcn(x, ["stack the blocks"])
    assert y.shape == (b * r, 3, 32, 32)
    y.square().mean().backward()
    trainable = [(n, p) for n, p in fcn.named_parameters() if p.requires_grad]
    assert trainable
    missing = [n for n, p in trainable if p.grad is None]
    assert not missing, missing
    assert fcn.spatial.encoder[0][0].weight.grad.abs().sum() > 0  # through the laterals and the output
    assert all(f.conv.weight.grad.abs().sum() > 0 for f in fcn.semantic.lateral_fusions)
    assert all(f.proj.weight.grad.abs().sum() > 0 for f in fcn.semantic.lang_fusions)
    assert all(p.grad is None for p in fcn.semantic.vision.parameters())  # frozen encoder


def test_two_stream_pick_add_fusion_and_one_stream():
    pick = build_fcn(two_stream_spec(), "pick", in_channels=6, out_channels=1, output_fusion={"type": "add"})
    x = raw_input(2, 64, 32)
    with torch.no_grad():
        y = pick(x, ["a", "b"])
        x1, lats = pick.spatial(x)
        x2, _ = pick.semantic(x, ["a", "b"], lats)
    torch.testing.assert_close(y, x1 + x2)
    x = x[:, :, :32]
    one = build_fcn({"type": "one_stream", "net": {"type": "resnet43_8s"}}, "pick", in_channels=6, out_channels=1,
                    output_fusion={"type": "add"})
    assert one(x, ["ignored by a language-free stream"]).shape == (2, 1, 32, 32)
    clip_only = build_fcn({"type": "one_stream", "net": {"type": "lingunet", "vision": VISION, "text": TEXT}},
                          None, in_channels=6, out_channels=3)
    assert clip_only(x, ["a", "b"]).shape == (2, 3, 32, 32)


def test_two_stream_without_laterals_uses_resnet43():
    spec = {"type": "two_stream", "spatial": {"type": "resnet43_8s"}, "laterals": False,
            "semantic": {"type": "unet_woskip", "vision": VISION}}
    fcn = build_fcn(spec, None, in_channels=6, out_channels=3, output_fusion={"type": "conv"})
    assert fcn.semantic.lateral_channels == [] and not fcn.uses_language
    assert fcn(raw_input(2, 32, 32)).shape == (2, 3, 32, 32)


def test_laterals_with_a_stream_that_has_none_is_a_spec_error():
    spec = {"type": "two_stream", "spatial": {"type": "resnet43_8s"},
            "semantic": {"type": "lingunet", "vision": VISION, "text": TEXT}}
    with pytest.raises(SpecError) as err:
        FCNS.validate(spec, "place.streams")
    assert err.value.path == "place.streams.laterals" and "resnet43_8s" in str(err.value)
    with pytest.raises(SpecError, match="laterals"):
        build_fcn(spec, "streams", in_channels=6, out_channels=3, output_fusion={"type": "conv"})
    woskip = {"type": "two_stream", "semantic": {"type": "unet_woskip", "vision": VISION}}
    with pytest.raises(SpecError, match="takes no laterals"):
        FCNS.validate(woskip, "streams")


def test_two_stream_needs_an_output_fusion_and_clean_specs():
    with pytest.raises(SpecError, match="output_fusion"):
        build_fcn(two_stream_spec(), "streams", in_channels=6, out_channels=3)
    with pytest.raises(SpecError, match="vision"):
        FCNS.validate(two_stream_spec(vison=VISION), "streams")
    with pytest.raises(SpecError, match="derived"):
        FCNS.validate({**two_stream_spec(), "in_channels": 6}, "streams")
    resolved = FCNS.validate(two_stream_spec(), "streams")
    assert resolved["spatial"] == {"type": "resnet45_10s", "batchnorm": False}
    assert resolved["semantic"]["lateral_fusion"] == {"type": "conv_lat"}
    assert resolved["semantic"]["lang_fusion"]["type"] == "mult"


# --------------------------------------------------------------------------------------------
# With the real CLIP encoders (random weights, nothing downloaded).


def _real_encoders():
    importlib.import_module("cliport.encoders")  # registers them
    assert "clip_rn50" in VISION_ENCODERS and "clip_text" in TEXT_ENCODERS
    return {"type": "clip_rn50", "weights": None}, {"type": "clip_text", "weights": None}


@pytest.mark.slow
def test_two_stream_with_real_clip_encoders():
    vision, text = _real_encoders()
    spec = {"type": "two_stream", "semantic": {"type": "lingunet", "vision": vision, "text": text}}
    fcn = build_fcn(spec, "pick", in_channels=6, out_channels=1, output_fusion={"type": "add"})
    assert fcn.semantic.vision.out_channels == [64, 256, 512, 1024, 2048]
    assert fcn.semantic.conv1[0].in_channels == 2048
    x = raw_input(2, 64, 64)  # one sample, two rotations
    y = fcn(x, ["put the red block in the blue bowl"])
    assert y.shape == (2, 1, 64, 64)
    y.mean().backward()
    assert fcn.semantic.conv1[0].weight.grad is not None
    # The frozen encoder's backbone is shared and held outside the module tree: no parameters of
    # the FCN, and no gradient reaches it.
    assert list(fcn.semantic.vision.parameters()) == []
    backbone = list(fcn.semantic.vision.backbone.parameters())
    assert backbone and all(p.grad is None and not p.requires_grad for p in backbone)


def test_two_stream_channels_last_and_bf16_autocast():
    fcn = build_fcn(two_stream_spec(), "fcn", in_channels=6, out_channels=3, output_fusion={"type": "conv"}).eval()
    x = raw_input(2, 32, 32)
    with torch.no_grad():
        ref = fcn(x, ["stack the blocks"])
        fcn = fcn.to(memory_format=torch.channels_last)
        x_cl = x.contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(fcn(x_cl, ["stack the blocks"]), ref, atol=1e-5, rtol=1e-4)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = fcn(x_cl, ["stack the blocks"])
    assert low.shape == ref.shape
    scale = ref.abs().max()
    assert (low.float() - ref).abs().max() <= 0.05 * scale + 1e-3
