"""Pick/place heads: shapes, batching, equivariance, rotations, correlation formulations, losses."""
import math
from typing import Annotated

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import cliport
from cliport import geometry
from cliport.features import expand_batch
from cliport.heads import (
    correlate,
    decode,
    heatmap_cross_entropy,
    rotated_crops,
    rotation_indices,
    transport_correlation,
)
from cliport.heads.rotation import rotate
from cliport.registry import DERIVED, FCNS, HEADS, SpecError

H, W = 320, 160
INSTRUCTIONS = ["put the red block in the bowl", "stack the blue blocks", "pack the box now"]


# -- small FCNs registered for these tests ---------------------------------------------------------
def _lang_bias(lang, n, device):
    """A per-instruction constant (so that language demonstrably reaches the FCN, per sample)."""
    if lang is None:
        return 0.0
    bias = torch.tensor([0.01 * len(s) for s in lang], device=device)
    return expand_batch(bias, n).view(n, 1, 1, 1)


@FCNS.register("test_heads_conv")
class ConvFCN(nn.Module):
    """Two 3x3 convs on the raw input /255 (no mean subtraction), so zero content looks like padding."""

    def __init__(self, *, in_channels: Annotated[int, DERIVED], out_channels: Annotated[int, DERIVED],
                 hidden: int = 8):
        super().__init__()
        g = torch.Generator().manual_seed(1234)
        self.conv1 = nn.Conv2d(in_channels, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, out_channels, 3, padding=1)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.2)

    def forward(self, x, lang=None):
        x = x / 255.0
        y = self.conv2(torch.relu(self.conv1(x)))
        return y + _lang_bias(lang, x.shape[0], x.device)


@FCNS.register("test_heads_identity")
class IdentityFCN(nn.Module):
    """Returns the first ``out_channels`` input channels (scaled): key = query = the image itself."""

    def __init__(self, *, in_channels: Annotated[int, DERIVED], out_channels: Annotated[int, DERIVED]):
        super().__init__()
        self.out_channels = out_channels

    def forward(self, x, lang=None):
        return x[:, : self.out_channels] / 255.0


CONV = {"type": "test_heads_conv"}
IDENTITY = {"type": "test_heads_identity"}


def make_image(b, h=H, w=W, seed=0):
    g = torch.Generator().manual_seed(seed)
    color = torch.rand(b, 3, h, w, generator=g) * 255
    height = (torch.rand(b, 1, h, w, generator=g) * 0.1).expand(-1, 3, -1, -1)
    return torch.cat([color, height], dim=1)


def pick_pixels(b, h=H, w=W, seed=0, margin=20):
    g = torch.Generator().manual_seed(seed + 100)
    return torch.stack([torch.randint(margin, h - margin, (b,), generator=g),
                        torch.randint(margin, w - margin, (b,), generator=g)], dim=1)


def build(type_, streams=CONV, **options):
    return HEADS.build({"type": type_, "output_fusion": None, **options}, "head", streams=streams, in_channels=6)


# -- shapes, batching, gradients -----------------------------------------------------------------------
@pytest.mark.parametrize("b", [1, 3])
def test_full_size_shapes(b):
    image = make_image(b)
    goal = INSTRUCTIONS[:b]
    pick, place = build("attention"), build("transport")
    with torch.no_grad():
        assert pick(image, goal).shape == (b, 1, H, W)
        assert place(image, goal, pivot=pick_pixels(b)).shape == (b, 36, H, W)
        out = place.predict(image, goal, pivot=pick_pixels(b))
    assert out.pixel.shape == (b, 2) and out.pixel.dtype == torch.long
    assert out.theta.shape == (b,) and out.heatmap.shape == (b, 36, H, W)
    assert torch.allclose(out.heatmap.sum(dim=(1, 2, 3)), torch.ones(b), atol=1e-4)


@pytest.mark.parametrize("type_,options", [("attention", {}), ("attention", {"n_rotations": 4}),
                                           ("transport", {}), ("transport", {"correlation": "fft"}),
                                           ("transport", {"resample": "original"})])
def test_batch_equals_single_calls(type_, options):
    h, w = 96, 64
    head = build(type_, **options).eval()
    image, pivot = make_image(3, h, w, seed=1), pick_pixels(3, h, w, seed=1)
    with torch.no_grad():
        batched = head(image, INSTRUCTIONS, pivot=pivot)
        singles = torch.cat([head(image[i:i + 1], INSTRUCTIONS[i:i + 1], pivot=pivot[i:i + 1]) for i in range(3)])
    assert torch.allclose(batched, singles, atol=1e-4, rtol=1e-4)
    # the goals differ per sample and the FCN uses them: rows are not interchangeable
    with torch.no_grad():
        swapped = head(image, INSTRUCTIONS[::-1], pivot=pivot)
    assert not torch.allclose(swapped, batched)


@pytest.mark.parametrize("type_", ["attention", "transport", "attention_image_goal", "transport_image_goal", "rotator"])
def test_gradient_reaches_every_fcn_parameter(type_):
    h, w = 64, 48
    head = build(type_, n_rotations=4)
    image, pivot = make_image(2, h, w), pick_pixels(2, h, w)
    goal = make_image(2, h, w, seed=5) if "image_goal" in type_ else INSTRUCTIONS[:2]
    loss = head.loss(image, goal, pick_pixels(2, h, w, seed=3), torch.tensor([0.3, 2.0]), pivot=pivot)
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    params = list(head.named_parameters())
    assert params
    for name, p in params:
        assert p.grad is not None, name
        # A bias that shifts every logit of a softmax equally (the rotator's last bias adds the
        # same constant to all k rotation scores) has an exactly zero gradient; weights must not.
        if p.dim() > 1:
            assert p.grad.abs().sum() > 0, name


# -- transport geometry ------------------------------------------------------------------------------
def test_transport_translation_equivariance():
    h, w, shift = 192, 128, (5, -3)
    head = build("transport").eval()
    image = torch.zeros(1, 6, h, w)
    inner = make_image(1, 96, 48, seed=2)
    image[:, :, 48:144, 40:88] = inner  # content away from the borders
    shifted = torch.roll(image, shifts=shift, dims=(2, 3))
    pivot = torch.tensor([[90, 60]])
    with torch.no_grad():
        a = head(image, None, pivot=pivot)
        b = head(shifted, None, pivot=pivot + torch.tensor(shift))
    m = 36 + 2 + 6  # kernel half + receptive field + shift
    expected = torch.roll(a, shifts=shift, dims=(2, 3))[..., m:h - m, m:w - m]
    assert torch.allclose(b[..., m:h - m, m:w - m], expected, atol=1e-4, rtol=1e-4)
    assert expected.abs().max() > 0.1


def _pattern(h, w, center, angle):
    """A smooth asymmetric blob pattern at ``center`` (u, v) rotated counter-clockwise on screen."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    dx, dy = xs - center[1], ys - center[0]
    # inverse rotation of the display coordinates: source offset of each destination pixel
    c, s = math.cos(angle), math.sin(angle)
    sx, sy = c * dx - s * dy, s * dx + c * dy
    blobs = [((0.0, 0.0), 4.0, 1.0), ((12.0, 0.0), 3.0, 0.8), ((0.0, -7.0), 2.5, 0.6), ((8.0, 9.0), 2.0, 0.5)]
    out = torch.zeros(h, w, dtype=torch.float64)
    for (bx, by), sigma, amp in blobs:
        out += amp * torch.exp(-((sx - bx) ** 2 + (sy - by) ** 2) / (2 * sigma ** 2))
    return out.float()


@pytest.mark.parametrize("index", [0, 3, 9, 22])
def test_rotated_crop_is_matched_at_its_rotation_index(index):
    h, w = 160, 128
    pick, target = (40, 40), (110, 84)
    scene = 0.5 * _pattern(h, w, pick, 0.0) + _pattern(h, w, target, math.radians(10 * index))
    image = (scene * 255).expand(1, 6, h, w).clone()
    head = build("transport", streams=IDENTITY, kernel_dim=1).eval()
    with torch.no_grad():
        logits = head(image, None, pivot=torch.tensor([pick]))
    out = decode(logits)
    assert out.pixel[0].tolist() == list(target)
    assert int(round(out.theta[0].item() / math.radians(10))) == index
    # exact mode: the score at the pick pixel, rotation 0, is the crop's own energy
    crop = rotated_crops(image[:, :1] / 255.0, torch.tensor([pick]), torch.zeros(1), 64)
    assert torch.allclose(logits[0, 0, pick[0], pick[1]], crop.square().sum(), rtol=1e-4)


def test_exact_and_original_differ_by_the_one_pixel_resize_only():
    g = torch.Generator().manual_seed(3)
    pad, h, w, r = 8, 24, 20, 3
    key = torch.randn(2, 3, h + 2 * pad, w + 2 * pad, generator=g)
    kernels = torch.randn(2 * r, 3, 2 * pad, 2 * pad, generator=g)
    exact = transport_correlation(key, kernels, (h, w), pad=pad, resample="exact")
    original = transport_correlation(key, kernels, (h, w), pad=pad, resample="original")
    # the original's code path, literally: conv2d(padding) -> bilinear resize -> crop
    literal = []
    for b in range(2):
        out = F.conv2d(key[b:b + 1], kernels[b * r:(b + 1) * r], padding=pad)
        out = F.interpolate(out, size=key.shape[-2:], mode="bilinear", align_corners=False)
        literal.append(out[:, :, pad:pad + h, pad:pad + w])
    assert torch.allclose(original, torch.cat(literal), atol=1e-3, rtol=1e-4)
    # exact is the valid correlation; original blends it with its next row/column
    valid = F.conv2d(key[:1], kernels[:r])
    assert torch.allclose(exact[:1], valid[:, :, :h, :w], atol=1e-3, rtol=1e-4)
    a_u = (pad + torch.arange(h) + 0.5) / (h + 2 * pad)
    a_v = (pad + torch.arange(w) + 0.5) / (w + 2 * pad)
    rows = valid[:, :, :h] * (1 - a_u.view(-1, 1)) + valid[:, :, 1:h + 1] * a_u.view(-1, 1)
    blended = rows[..., :w] * (1 - a_v) + rows[..., 1:w + 1] * a_v
    assert torch.allclose(original[:1], blended, atol=1e-3, rtol=1e-4)
    assert not torch.allclose(original, exact, atol=1e-2)


def test_original_resample_through_the_head():
    h, w = 64, 48
    head = build("transport", streams=IDENTITY, resample="original", crop_size=32, n_rotations=8).eval()
    image, pivot = make_image(2, h, w), pick_pixels(2, h, w, margin=8)
    with torch.no_grad():
        ours = head(image, None, pivot=pivot)
        key = head.key(head.pad_image(image))
        kernels = head.query(head.crops(image, pivot))
        ref = torch.cat([F.conv2d(key[b:b + 1], kernels[8 * b:8 * (b + 1)], padding=16) for b in range(2)])
        ref = F.interpolate(ref, size=key.shape[-2:], mode="bilinear", align_corners=False)[:, :, 16:-16, 16:-16]
    assert ours.shape == ref.shape == (2, 8, h, w)
    assert torch.allclose(ours, ref, atol=1e-3, rtol=1e-4)


# -- correlation formulations ------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["direct", "fft", "conv2d"])
def test_correlation_matches_conv2d_values_and_gradients(method):
    g = torch.Generator().manual_seed(4)
    b, r = 2, 5
    key = torch.randn(b, 3, 40, 30, generator=g, requires_grad=True)
    kernels = torch.randn(b * r, 3, 16, 16, generator=g, requires_grad=True)
    grad_out = torch.randn(b, r, 20, 12, generator=g)
    ref_out = torch.cat([F.conv2d(key[i:i + 1], kernels[i * r:(i + 1) * r])[:, :, :20, :12] for i in range(b)])
    ref_gk, ref_gw = torch.autograd.grad(ref_out, (key, kernels), grad_out)
    out = correlate(key, kernels, (20, 12), method=method)
    gk, gw = torch.autograd.grad(out, (key, kernels), grad_out)
    assert torch.allclose(out, ref_out, atol=1e-3, rtol=1e-4)
    assert torch.allclose(gk, ref_gk, atol=1e-3, rtol=1e-4)
    assert torch.allclose(gw, ref_gw, atol=1e-3, rtol=1e-4)


@pytest.mark.parametrize("method", ["direct", "fft"])
def test_correlation_gradcheck_float64(method):
    g = torch.Generator().manual_seed(5)
    key = torch.randn(2, 2, 7, 6, generator=g, dtype=torch.float64, requires_grad=True)
    kernels = torch.randn(4, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda k, w: correlate(k, w, (4, 3), method=method), (key, kernels))


def test_correlation_rejects_bad_shapes():
    with pytest.raises(ValueError, match="multiple of the batch"):
        correlate(torch.zeros(2, 3, 10, 10), torch.zeros(3, 3, 4, 4))
    with pytest.raises(ValueError, match="channels"):
        correlate(torch.zeros(1, 3, 10, 10), torch.zeros(3, 2, 4, 4))
    with pytest.raises(ValueError, match="exceeds"):
        correlate(torch.zeros(1, 3, 10, 10), torch.zeros(3, 3, 4, 4), (8, 7))


# -- rotations -------------------------------------------------------------------------------------------------
def test_rotated_crops_conventions():
    image = make_image(2, 48, 40, seed=6)
    pivot = torch.tensor([[20, 18], [3, 35]])
    crops = rotated_crops(image, pivot, torch.tensor([0.0, math.pi / 2]), 33).view(2, 2, 6, 33, 33)
    # angle 0: the plain window around the pivot (zeros outside the image)
    padded = F.pad(image, (16, 16, 16, 16))
    for b in range(2):
        u, v = pivot[b].tolist()
        assert torch.allclose(crops[b, 0], padded[b, :, u:u + 33, v:v + 33], atol=1e-3)
    # 90 degrees is a counter-clockwise quarter turn as displayed (numpy/torch rot90)
    assert torch.allclose(crops[:, 1], torch.rot90(crops[:, 0], 1, dims=(-2, -1)), atol=1e-3)


def test_rotate_round_trip_and_whole_image_equivalence():
    image = make_image(1, 64, 64, seed=7)
    angles = torch.tensor([0.0, 0.7, 2.0])
    rotated = rotate(image.repeat_interleave(3, 0), angles, (32, 32))
    # rotating the whole image then cropping equals sampling the rotated crop directly
    direct = rotated_crops(image, torch.tensor([[32, 32]]), angles, 16)
    assert torch.allclose(direct, rotated[:, :, 24:40, 24:40], atol=1e-3)
    # quarter turns are exact and invertible
    quarter = rotate(image.repeat_interleave(2, 0), torch.tensor([math.pi / 2, -math.pi / 2]), (32, 32))
    back = rotate(quarter, torch.tensor([-math.pi / 2, math.pi / 2]), (32, 32))
    inner = (slice(None), slice(None), slice(1, -1), slice(1, -1))  # the outermost ring may leave the frame
    assert torch.allclose(back[inner], image.expand(2, -1, -1, -1)[inner], atol=1e-2)


def _kornia_041_rotate_then_crop(image, pivot, angle_deg, pad, size):
    """The original's path, literally: pad, kornia 0.4.1 get_rotation_matrix2d + warp_affine
    (pixel coordinates normalised by (W-1), affine_grid/grid_sample with align_corners=False), crop."""
    x = F.pad(image, (pad, pad, pad, pad)).double()
    hp, wp = x.shape[-2:]
    cy, cx = pivot[0] + pad, pivot[1] + pad
    a = math.radians(angle_deg)
    alpha, beta = math.cos(a), math.sin(a)
    m = torch.tensor([[alpha, beta, (1 - alpha) * cx - beta * cy],
                      [-beta, alpha, beta * cx + (1 - alpha) * cy], [0, 0, 1]], dtype=torch.float64)
    norm = torch.tensor([[2 / (wp - 1), 0, -1], [0, 2 / (hp - 1), -1], [0, 0, 1]], dtype=torch.float64)
    dst_norm_trans_src_norm = norm @ m @ torch.inverse(norm)
    theta = torch.inverse(dst_norm_trans_src_norm)[:2].unsqueeze(0)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    warped = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    h = size // 2
    return warped[..., cy - h:cy + size - h, cx - h:cx + size - h].float()


def test_kornia_rotation_switch_reproduces_the_original_crops():
    image = make_image(1, 96, 64, seed=10)
    pivot = (40, 25)
    angles = torch.tensor([0.0, math.radians(10), math.radians(130), math.radians(350)])
    ours = rotated_crops(image, torch.tensor([pivot]), angles, 32, kornia_pad=16)
    exact = rotated_crops(image, torch.tensor([pivot]), angles, 32)
    for r, deg in enumerate([0, 10, 130, 350]):
        ref = _kornia_041_rotate_then_crop(image, pivot, deg, 16, 32)[0]
        assert torch.allclose(ours[r], ref, atol=1e-2), deg
        if deg:
            assert not torch.allclose(exact[r], ref, atol=1.0)  # the original is off by a fraction of a pixel
    head = build("transport", rotation="kornia", crop_size=32)
    crops = head.crops(image, torch.tensor([pivot]))
    ref = _kornia_041_rotate_then_crop(image, pivot, 10 * 3, 16, 32)[0]
    assert torch.allclose(crops[3], ref, atol=1e-2)


def test_attention_rotations_undo_themselves():
    head = build("attention", streams=IDENTITY, n_rotations=4).eval()
    image = make_image(1, 64, 48, seed=8)
    with torch.no_grad():
        logits = head(image)
    assert logits.shape == (1, 4, 64, 48)
    expected = image[:, :1] / 255.0
    for r in range(4):  # quarter turns about the padded centre; row/column 0 may leave the frame
        assert torch.allclose(logits[:, r, 1:-1, 1:-1], expected[:, 0, 1:-1, 1:-1], atol=1e-3), r


def test_rotation_indices_match_geometry():
    thetas = [0.0, 0.08, 0.09, -0.1, math.pi, 2 * math.pi - 0.01, 7.0, -3.3]
    got = rotation_indices(torch.tensor(thetas), 36).tolist()
    assert got == [geometry.rotation_index(t, 36) for t in thetas]
    assert rotation_indices(torch.tensor(thetas), 1).tolist() == [0] * len(thetas)


# -- losses and decoding ------------------------------------------------------------------------------------
def test_loss_closed_form_mean_and_sum():
    b, r, h, w = 2, 4, 5, 3
    logits = torch.zeros(b, r, h, w)
    logits[0, 1, 2, 1] = 3.0  # the label of sample 0
    logits[0, 0, 0, 0] = 1.0
    logits[1, 3, 4, 2] = -2.0  # the label of sample 1
    pixel = torch.tensor([[2, 1], [4, 2]])
    theta = torch.tensor([2 * math.pi / r, 3 * 2 * math.pi / r])
    n = r * h * w
    ce0 = -(3.0 - math.log(math.exp(3.0) + math.exp(1.0) + (n - 2)))
    ce1 = -(-2.0 - math.log(math.exp(-2.0) + (n - 1)))
    total = heatmap_cross_entropy(logits, pixel, theta, "sum")
    mean = heatmap_cross_entropy(logits, pixel, theta, "mean")
    assert total.item() == pytest.approx((ce0 + ce1) / 2, rel=1e-5)
    assert mean.item() == pytest.approx((ce0 + ce1) / 2 / n, rel=1e-5)
    # the original's formulation: mean over all elements of -label * log_softmax, batch of one
    label = torch.zeros(1, n)
    label[0, 1 * h * w + 2 * w + 1] = 1
    original = (-label * torch.log_softmax(logits[:1].reshape(1, -1), dim=1)).mean()
    assert heatmap_cross_entropy(logits[:1], pixel[:1], theta[:1]).item() == pytest.approx(original.item(), rel=1e-5)
    with pytest.raises(ValueError, match="outside"):
        heatmap_cross_entropy(logits, torch.tensor([[5, 0], [0, 0]]), theta)


def test_head_loss_uses_its_reduction_and_decode_finds_the_peak():
    h, w = 48, 32
    image, pivot = make_image(1, h, w), pick_pixels(1, h, w, margin=8)
    pixel, theta = torch.tensor([[10, 7]]), torch.tensor([math.radians(40)])
    mean_head = build("transport", n_rotations=36, loss_reduction="mean")
    sum_head = build("transport", n_rotations=36, loss_reduction="sum")
    sum_head.load_state_dict(mean_head.state_dict())
    with torch.no_grad():
        logits = mean_head(image, None, pivot=pivot)
        mean, total = mean_head.loss(image, None, pixel, theta, pivot), sum_head.loss(image, None, pixel, theta, pivot)
    flat = logits.reshape(1, -1)
    ce = -torch.log_softmax(flat, dim=1)[0, 4 * h * w + 10 * w + 7]
    assert total.item() == pytest.approx(ce.item(), rel=1e-5)
    assert mean.item() == pytest.approx(ce.item() / (36 * h * w), rel=1e-5)
    peak = torch.full((2, 36, h, w), -5.0)
    peak[0, 4, 10, 7] = 5.0
    peak[1, 35, 0, 31] = 5.0
    out = decode(peak)
    assert out.pixel.tolist() == [[10, 7], [0, 31]]
    assert out.theta.tolist() == pytest.approx([math.radians(40), math.radians(350)], rel=1e-6)


# -- image-goal and rotator heads -------------------------------------------------------------------------
def test_image_goal_heads():
    h, w = 64, 48
    image, goal, pivot = make_image(2, h, w), make_image(2, h, w, seed=9), pick_pixels(2, h, w)
    pick, place = build("attention_image_goal"), build("transport_image_goal")
    plain = build("attention")
    plain.load_state_dict(pick.state_dict())
    with torch.no_grad():
        logits = pick(image, goal)
        assert torch.allclose(logits, plain(image * goal), atol=1e-5)  # element-wise product of the images
        place_logits = place(image, goal, pivot=pivot)
        assert place_logits.shape == (2, 36, h, w)
        # the goal network's features are added to the key and to the kernels
        key, kernels = place.features(image, goal, pivot)
        assert torch.allclose(key, place.key(place.pad_image(image)) + place.goal_net(place.pad_image(goal)), atol=1e-5)
        assert torch.allclose(place_logits, place.correlate(key, kernels, (h, w)), atol=1e-4)
        assert not torch.allclose(place(image, image, pivot=pivot), place_logits)
    out = place.predict(image, goal, pivot=pivot)
    assert out.pixel.shape == (2, 2) and out.heatmap.shape == (2, 36, h, w)
    assert pick.predict(image, goal).heatmap.shape == (2, 1, h, w)
    loss = place.loss(image, goal, pick_pixels(2, h, w, seed=4), torch.tensor([0.0, 1.0]), pivot=pivot)
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="goal image"):
        pick(image, ["a string goal", "another"])


def test_rotator_head():
    h, w = 64, 48
    head = build("rotator", n_rotations=8, crop_size=32)
    image, pixel = make_image(2, h, w), torch.tensor([[30, 20], [5, 40]])
    theta = torch.tensor([0.0, 3 * 2 * math.pi / 8])
    logits = head(image, INSTRUCTIONS[:2], pivot=pixel)
    assert logits.shape == (2, 8, h, w)
    loss = head.loss(image, INSTRUCTIONS[:2], pixel, theta)
    with torch.no_grad():
        locator = head.locator(image, INSTRUCTIONS[:2])
        scores = head.rotation_logits(image, INSTRUCTIONS[:2], pixel)
    loc_ce = F.cross_entropy(locator.reshape(2, -1), pixel[:, 0] * w + pixel[:, 1], reduction="none") / (h * w)
    rot_ce = F.cross_entropy(scores, torch.tensor([0, 3]), reduction="none") / 8
    assert loss.item() == pytest.approx((loc_ce + rot_ce).mean().item(), rel=1e-5)
    # the joint distribution factorises: p(r, u, v) = p_locator(u, v) * p_rotator(r)
    joint = torch.softmax(logits.detach().reshape(2, -1), 1).view(2, 8, h, w)
    assert torch.allclose(joint.sum(1), torch.softmax(locator.reshape(2, -1), 1).view(2, h, w), atol=1e-6)
    assert torch.allclose(joint.sum((2, 3)), torch.softmax(scores, 1), atol=1e-6)
    out = head.predict(image, INSTRUCTIONS[:2])
    flat = locator.reshape(2, -1).argmax(1)
    assert out.pixel.tolist() == torch.stack([flat // w, flat % w], 1).tolist()
    at_pixel = head.rotation_logits(image, INSTRUCTIONS[:2], out.pixel).argmax(1)
    assert out.theta.tolist() == pytest.approx((at_pixel.float() * 2 * math.pi / 8).tolist())
    assert out.heatmap.shape == (2, 8, h, w)


# -- query_rotation: features (rotate the query features instead of the input) ----------------------------
def test_query_window_holds_every_rotated_crop():
    from cliport.heads.transport import query_window

    for crop in (16, 32, 64, 128):
        side = query_window(crop)
        assert side % 16 == 0
        # farthest bilinear tap of a rotated crop (corner at 45 degrees, plus one neighbour)
        reach = (crop // 2) * math.sqrt(2) + 1
        assert side // 2 - 1 >= reach and side - 16 < 2 * reach + 2


@pytest.mark.parametrize("type_", ["transport", "transport_image_goal"])
def test_rotating_identity_features_equals_rotating_the_input(type_):
    # The identity FCN commutes with rotation, so both query modes must give the same kernels
    # and the same logits; a real FCN does not (that is the approximation).
    image = make_image(2, 160, 128)
    goal = make_image(2, 160, 128, seed=5) if type_ == "transport_image_goal" else None
    pivot = torch.tensor([[20, 30], [100, 90]])  # one pivot near the border: zeros outside
    heads = {q: build(type_, streams=IDENTITY, kernel_dim=2, query_rotation=q).eval() for q in ("input", "features")}
    with torch.no_grad():
        k_in = heads["input"].query_kernels(heads["input"].query, image, pivot)
        k_ft = heads["features"].query_kernels(heads["features"].query, image, pivot)
        assert k_ft.shape == k_in.shape == (2 * 36, 2, 64, 64)
        assert torch.allclose(k_ft, k_in, atol=1e-4)
        assert torch.allclose(heads["features"](image, goal, pivot=pivot), heads["input"](image, goal, pivot=pivot),
                              rtol=1e-4, atol=1e-3)
    conv = {q: build(type_, kernel_dim=2, query_rotation=q).eval() for q in ("input", "features")}
    with torch.no_grad():
        a = conv["input"](image, goal, pivot=pivot)
        b = conv["features"](image, goal, pivot=pivot)
    assert a.shape == b.shape and not torch.allclose(a, b, atol=1e-3)


def test_feature_rotation_trains_and_batches():
    head = build("transport", kernel_dim=2, query_rotation="features")
    image, pivot = make_image(3, 96, 64), pick_pixels(3, 96, 64)
    together = head(image, INSTRUCTIONS, pivot=pivot)
    for i in range(3):
        alone = head(image[i:i + 1], INSTRUCTIONS[i:i + 1], pivot=pivot[i:i + 1])
        assert torch.allclose(together[i:i + 1], alone, atol=1e-4, rtol=1e-4)
    head.loss(image, INSTRUCTIONS, pick_pixels(3, 96, 64, seed=7), torch.zeros(3), pivot=pivot).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.query.parameters())


def test_feature_rotation_spec_switch():
    resolved = HEADS.validate({"type": "transport"}, "place")
    assert resolved["query_rotation"] == "input"
    spec = cliport.validate(cliport.load_spec("cliport", ["place.query_rotation=features"]))
    assert spec["place"]["query_rotation"] == "features"
    with pytest.raises(SpecError) as err:
        HEADS.validate({"type": "transport", "query_rotation": "features", "rotation": "kornia"}, "place")
    assert err.value.path == "place.rotation"
    with pytest.raises(SpecError, match="query_rotation"):
        HEADS.validate({"type": "transport", "query_rotation": "output"}, "place")


def test_unpadded_pick_switch():
    image = make_image(2, 96, 64)
    padded, unpadded = build("attention").eval(), build("attention", pad_to_square=False).eval()
    unpadded.load_state_dict(padded.state_dict())
    with torch.no_grad():
        a, b = padded(image, INSTRUCTIONS[:2]), unpadded(image, INSTRUCTIONS[:2])
        # the same FCN on the image alone: equal away from the side borders, different at them
        direct = unpadded.fcn(image, INSTRUCTIONS[:2])
    assert a.shape == b.shape == (2, 1, 96, 64)
    assert torch.equal(b, direct)
    assert torch.allclose(a[..., 4:-4], b[..., 4:-4], atol=1e-5)
    assert not torch.allclose(a, b, atol=1e-3)
    with pytest.raises(SpecError) as err:
        HEADS.validate({"type": "attention", "pad_to_square": False, "n_rotations": 4}, "pick")
    assert err.value.path == "pick.pad_to_square"
    assert HEADS.validate({"type": "attention_image_goal", "pad_to_square": False}, "pick")["pad_to_square"] is False


# -- specs -------------------------------------------------------------------------------------------------
def test_crop_size_must_be_a_multiple_of_16():
    with pytest.raises(SpecError) as err:
        HEADS.validate({"type": "transport", "crop_size": 40}, "place")
    assert err.value.path == "place.crop_size"
    with pytest.raises(SpecError) as err:
        cliport.validate(cliport.load_spec("cliport", ["place.crop_size=72"]))
    assert err.value.path == "place.crop_size"
    with pytest.raises(SpecError) as err:
        HEADS.validate({"type": "rotator", "crop_size": 20}, "pick")
    assert err.value.path == "pick.crop_size"
    with pytest.raises(SpecError) as err:
        HEADS.validate({"type": "transport", "n_rotations": 0}, "place")
    assert err.value.path == "place.n_rotations"
    with pytest.raises(SpecError, match="correlation"):
        HEADS.validate({"type": "transport", "correlation": "fast"}, "place")
    resolved = HEADS.validate({"type": "transport", "crop_size": 48}, "place")
    assert resolved["correlation"] == "direct" and resolved["resample"] == "exact"


def test_place_heads_need_a_pivot():
    head = build("transport")
    with pytest.raises(ValueError, match="pivot"):
        head(make_image(1, 48, 32))


# -- the real spatial stream ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_real_resnet43_heads_full_size():
    streams = {"type": "one_stream", "net": {"type": "resnet43_8s"}}
    torch.manual_seed(0)
    pick, place = build("attention", streams=streams), build("transport", streams=streams)
    image, pivot = make_image(1), pick_pixels(1)
    assert pick(image).shape == (1, 1, H, W)
    loss = place.loss(image, None, pick_pixels(1, seed=2), torch.tensor([1.0]), pivot=pivot)
    loss.backward()
    grads = [p.grad for p in place.parameters()]
    assert all(g is not None for g in grads) and sum(bool(g.abs().sum() > 0) for g in grads) >= 0.9 * len(grads)


def test_act_composes_the_place_yaw_from_the_pick_and_the_relative_transport_angle(monkeypatch):
    """The transport is trained on the place angle relative to the pick, so the place pose's
    yaw is -(pick angle + transport angle); the original's -transport alone agrees only while
    the pick has one rotation."""
    import numpy as np

    from cliport.heads.losses import HeadOutput

    policy = cliport.create_policy("transporter", ["place.n_rotations=4"])
    t0, t1 = math.pi / 2, math.pi / 4

    def fixed(pixel, theta):
        return lambda image, goal=None, pivot=None: HeadOutput(
            torch.tensor([pixel]), torch.tensor([theta]), torch.zeros(1, 1, 320, 160))

    monkeypatch.setattr(policy.pick, "predict", fixed((100, 50), t0))
    monkeypatch.setattr(policy.place, "predict", fixed((200, 80), t1))
    height = np.zeros((320, 160), np.float32)
    height[100, 50], height[200, 80] = 0.03, 0.07
    obs = {"color": np.zeros((320, 160, 3), np.uint8), "height": height}
    action = policy.act(obs)
    assert (action.pick, action.place) == ((100, 50), (200, 80))
    # each pose's z is the height under its own pixel
    assert tuple(action.pick_pose[:3]) == geometry.pix_to_xyz((100, 50), height)
    assert tuple(action.place_pose[:3]) == geometry.pix_to_xyz((200, 80), height)
    assert action.pick_pose[3] == pytest.approx(-t0)
    assert action.place_pose[3] == pytest.approx(-(t0 + t1))
    monkeypatch.setattr(policy.pick, "predict", fixed((100, 50), 0.0))
    assert policy.act(obs).place_pose[3] == pytest.approx(-t1)  # one pick rotation: the original's -t1
