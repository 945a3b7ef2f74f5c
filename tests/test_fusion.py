"""Contract and behaviour tests of the fusion ops (registry ``fusions``)."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

import cliport.fusion  # noqa: F401  (registers the ops)
from cliport.fusion import tile_like
from cliport.registry import FUSIONS, SpecError

BUILTIN = ["add", "mult", "max", "concat", "conv", "conv_lat", "deep_conv", "film"]
C, D, B, R, H, W = 8, 12, 2, 36, 5, 7


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _build(name, *, vector_dim=None, lateral_channels=None):
    derived = {"channels": C, "vector_dim": vector_dim}
    if lateral_channels is not None:
        derived["lateral_channels"] = lateral_channels
    return FUSIONS.build({"type": name}, None, **derived)


def _expected_out(op, x2_channels):
    if op.registry_name == "concat":
        return C + x2_channels
    return C


def test_every_builtin_is_registered():
    assert set(BUILTIN) <= set(FUSIONS.names())


@pytest.mark.parametrize("name", BUILTIN)
@pytest.mark.parametrize("n", [B, B * R])
def test_contract_map_x2(name, n):
    g = _gen()
    op = _build(name)
    x1 = torch.randn(n, C, H, W, generator=g)
    x2 = torch.randn(n, C, H, W, generator=g)
    out = op(x1, x2)
    assert out.shape == (n, op.out_channels, H, W)
    assert op.out_channels == _expected_out(op, C)
    # a map given once per sample is repeated over that sample's rotations
    x2_small = torch.randn(B, C, H, W, generator=g)
    torch.testing.assert_close(op(x1, x2_small), op(x1, x2_small.repeat_interleave(n // B, dim=0)))


@pytest.mark.parametrize("name", BUILTIN)
@pytest.mark.parametrize("n", [B, B * R])
def test_contract_vector_x2(name, n):
    g = _gen(1)
    op = _build(name, vector_dim=D)
    x1 = torch.randn(n, C, H, W, generator=g)
    v = torch.randn(B, D, generator=g)
    out = op(x1, v)
    assert out.shape == (n, op.out_channels, H, W)
    assert op.out_channels == _expected_out(op, C)
    # the same vector per sample, given to each rotation explicitly, gives the same result
    torch.testing.assert_close(out, op(x1, v.repeat_interleave(n // B, dim=0)))
    # gradients reach the trainable parts and the vector
    v = v.clone().requires_grad_(True)
    op(x1, v).square().mean().backward()
    assert v.grad is not None and v.grad.abs().sum() > 0
    for pname, p in op.named_parameters():
        assert p.grad is not None, f"{name}: no gradient for {pname}"


@pytest.mark.parametrize("name", ["add", "mult", "max", "conv", "deep_conv"])
def test_unprojected_vector_of_channel_width(name):
    op = _build(name)
    assert op.proj is None
    x1 = torch.randn(B * R, C, H, W, generator=_gen(2))
    v = torch.randn(B, C, generator=_gen(3))
    assert op(x1, v).shape == (B * R, C, H, W)
    with pytest.raises(ValueError, match="channels"):
        op(x1, torch.randn(B, C + 1))


def test_tiling_is_interleaved_per_sample():
    # Row b*R + r must carry sample b's vector at every position.
    v = torch.arange(B * C, dtype=torch.float32).view(B, C)
    x1 = torch.zeros(B * R, C, H, W)
    tiled = tile_like(v, x1)
    assert tiled.shape == (B * R, C, H, W)
    for b in range(B):
        for r in (0, R - 1):
            assert torch.equal(tiled[b * R + r, :, 2, 3], v[b])
    with pytest.raises(ValueError, match="multiple"):
        tile_like(torch.randn(3, C), x1[:10])


def test_elementwise_semantics():
    g = _gen(4)
    x1 = torch.randn(B, C, H, W, generator=g)
    x2 = torch.randn(B, C, H, W, generator=g)
    torch.testing.assert_close(_build("add")(x1, x2), x1 + x2)
    torch.testing.assert_close(_build("mult")(x1, x2), x1 * x2)
    torch.testing.assert_close(_build("max")(x1, x2), torch.maximum(x1, x2))
    torch.testing.assert_close(_build("concat")(x1, x2), torch.cat([x1, x2], 1))


def test_vector_projection_then_hadamard():
    g = _gen(5)
    op = _build("mult", vector_dim=D)
    x1 = torch.randn(B * R, C, H, W, generator=g)
    v = torch.randn(B, D, generator=g)
    proj = op.proj(v)  # [B, C]
    expected = x1 * proj.repeat_interleave(R, 0)[:, :, None, None]
    torch.testing.assert_close(op(x1, v), expected)


def test_conv_is_relu_concat_then_1x1_without_bias():
    g = _gen(6)
    op = _build("conv")
    assert op.conv.bias is None and op.conv.weight.shape == (C, 2 * C, 1, 1)
    x1 = torch.randn(B, C, H, W, generator=g)
    x2 = torch.randn(B, C, H, W, generator=g)
    expected = F.conv2d(F.relu(torch.cat([x1, x2], 1)), op.conv.weight)
    torch.testing.assert_close(op(x1, x2), expected)
    # a 3-channel transport fusion (the original's default): 6 -> 3
    op3 = FUSIONS.build({"type": "conv"}, None, channels=3)
    assert op3.conv.weight.shape == (3, 6, 1, 1)


def test_conv_lat_channels():
    g = _gen(7)
    lat_c = 20
    op = _build("conv_lat", lateral_channels=lat_c)
    assert op.conv.weight.shape == (C, C + lat_c, 1, 1) and op.conv.bias is None
    x1 = torch.randn(B, C, H, W, generator=g)
    lat = torch.randn(B, lat_c, H, W, generator=g)
    out = op(x1, lat)
    assert out.shape == (B, C, H, W)
    torch.testing.assert_close(out, F.conv2d(F.relu(torch.cat([x1, lat], 1)), op.conv.weight))
    with pytest.raises(ValueError, match="channels"):
        op(x1, torch.randn(B, lat_c + 1, H, W))


def test_deep_conv_structure():
    op = _build("deep_conv")
    convs = [m for m in op.conv if isinstance(m, torch.nn.Conv2d)]
    assert [tuple(m.weight.shape[:2]) for m in convs] == [(C, 2 * C), (C, C), (C, C)]
    assert all(m.bias is None for m in convs)


def test_film_semantics():
    g = _gen(8)
    op = _build("film", vector_dim=D)
    assert op.gamma.weight.shape == (C, D) and op.beta.weight.shape == (C, D)
    x1 = torch.randn(B * R, C, H, W, generator=g)
    v = torch.randn(B, D, generator=g)
    gamma = op.gamma(v).repeat_interleave(R, 0)[:, :, None, None]
    beta = op.beta(v).repeat_interleave(R, 0)[:, :, None, None]
    torch.testing.assert_close(op(x1, v), x1 * gamma + beta)
    with pytest.raises(ValueError, match="vector"):
        op(x1, torch.randn(B * R, C, H, W))


def test_shape_errors_are_clear():
    op = _build("add")
    with pytest.raises(ValueError, match=r"\[N, 8, H, W\]"):
        op(torch.randn(B, C + 1, H, W), torch.randn(B, C + 1, H, W))
    with pytest.raises(ValueError, match="spatial size"):
        op(torch.randn(B, C, H, W), torch.randn(B, C, H + 1, W))
    opv = _build("mult", vector_dim=D)
    with pytest.raises(ValueError, match=r"\[B, 12\]"):
        opv(torch.randn(B, C, H, W), torch.randn(B, D + 1))


def test_derived_values_are_not_spec_options():
    with pytest.raises(SpecError, match="derived"):
        FUSIONS.validate({"type": "conv", "channels": 3}, "place.output_fusion")
    with pytest.raises(SpecError, match="needs derived"):
        FUSIONS.build({"type": "conv"}, "output_fusion")


def test_channels_last_and_bf16_autocast():
    op = _build("conv", vector_dim=D)
    x1 = torch.randn(B * R, C, H, W).to(memory_format=torch.channels_last)
    v = torch.randn(B, D)
    ref = op(x1.contiguous(), v)
    torch.testing.assert_close(op(x1, v), ref)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = op(x1, v)
    assert out.shape == ref.shape
    torch.testing.assert_close(out.float(), ref, atol=0.1, rtol=0.05)
