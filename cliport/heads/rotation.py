"""Image rotations about a pivot pixel, as a batch dimension.

Convention (as the original's kornia ``ImageRotator``): rotation ``r`` of ``R`` is
``r * 360 / R`` degrees, a positive angle turns the image **counter-clockwise as displayed**
(row 0 at the top), sampling is bilinear with zeros outside the image. The pivot is a pixel
``(u, v)`` (row, column) and stays fixed.

In pixel coordinates (``x`` = column, ``y`` = row, pixel centres at integers) the rotated image
``J`` of ``I`` by angle ``a`` about ``c`` is ``J(p) = I(c + M(a) (p - c))`` with
``M(a) = [[cos a, -sin a], [sin a, cos a]]`` acting on ``(x, y)``.

Everything is expressed as one ``grid_sample`` call: :func:`rotated_crops` samples the R rotated
windows around each pivot directly from the image (no rotated copy of the whole image is ever
made), which equals rotating the zero-padded image and cropping.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["rotation_angles", "rotate", "rotated_crops", "pad_to", "crop_center"]


def rotation_angles(n_rotations: int, *, device=None, dtype=torch.float32, reverse: bool = False) -> torch.Tensor:
    """The ``n_rotations`` angles ``r * 2 pi / n`` in radians (negated with ``reverse``)."""
    angles = torch.arange(n_rotations, device=device, dtype=torch.float64) * (2.0 * math.pi / n_rotations)
    return (-angles if reverse else angles).to(dtype)


def _normalise(coord: torch.Tensor, size: int) -> torch.Tensor:
    # pixel index -> grid_sample's [-1, 1] coordinate with align_corners=False
    return (2.0 * coord + 1.0) / size - 1.0


def _sample(x: torch.Tensor, src_x: torch.Tensor, src_y: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``x [B,C,H,W]`` at pixel coordinates ``src_* [B,Ho,Wo]`` (zeros outside)."""
    h, w = x.shape[-2:]
    grid = torch.stack([_normalise(src_x, w), _normalise(src_y, h)], dim=-1).to(x.dtype)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def rotated_crops(
    x: torch.Tensor, pivots: torch.Tensor, angles: torch.Tensor, size: int, *,
    kornia_pad: int | None = None,
) -> torch.Tensor:
    """``size`` x ``size`` windows of ``x`` rotated about each pivot, one per angle.

    ``x`` is ``[B, C, H, W]``, ``pivots`` ``[B, 2]`` pixel ``(u, v)`` (any integer or float),
    ``angles`` ``[R]`` radians. Returns ``[B*R, C, size, size]`` with row ``b*R + r`` the crop of
    image ``b`` rotated by ``angles[r]``. Crop pixel ``(size//2, size//2)`` is the pivot; rows
    ``u - size//2 ... u + size - size//2 - 1``, as the original's ``crop`` after ``ImageRotator``.
    At angle 0 the crop is the plain window (outside the image: zeros).

    ``kornia_pad=p`` reproduces the original's sampling instead: kornia 0.4.1 ``warp_affine`` of
    the image zero-padded by ``p`` (size ``Hp x Wp``), which normalises pixel coordinates by
    ``(W-1)`` but samples with ``align_corners=False``. In pixel coordinates that is
    ``src = S M S^-1 (dst + 1/2 - S c) + S c - 1/2`` with ``S = diag(Wp/(Wp-1), Hp/(Hp-1))``:
    a rotation about a point up to half a pixel off the pivot, slightly anisotropic.
    """
    b, c, h, w = x.shape
    r = angles.shape[0]
    work = torch.float64 if x.dtype == torch.float64 else torch.float32
    offsets = torch.arange(size, device=x.device, dtype=work) - size // 2
    dy, dx = torch.meshgrid(offsets, offsets, indexing="ij")  # [S, S] destination offsets
    cos = torch.cos(angles.to(device=x.device, dtype=work)).view(r, 1, 1)
    sin = torch.sin(angles.to(device=x.device, dtype=work)).view(r, 1, 1)
    piv = pivots.to(device=x.device, dtype=work)
    if kornia_pad is None:
        off_x = cos * dx - sin * dy  # [R, S, S] source offsets
        off_y = sin * dx + cos * dy
        src_y = piv[:, 0].view(b, 1, 1, 1) + off_y  # [B, R, S, S]
        src_x = piv[:, 1].view(b, 1, 1, 1) + off_x
    else:
        p = int(kornia_pad)
        sy, sx = (h + 2 * p) / (h + 2 * p - 1), (w + 2 * p) / (w + 2 * p - 1)
        cy = (piv[:, 0] + p).view(b, 1, 1, 1)  # pivot in padded coordinates
        cx = (piv[:, 1] + p).view(b, 1, 1, 1)
        qx = (cx + dx + 0.5 - sx * cx) / sx  # S^-1 (dst + 1/2 - S c)
        qy = (cy + dy + 0.5 - sy * cy) / sy
        src_x = sx * (cos * qx - sin * qy) + sx * cx - 0.5 - p
        src_y = sy * (sin * qx + cos * qy) + sy * cy - 0.5 - p
    # all R crops of one image in one sampling call: stack them along the grid's rows
    out = _sample(x, src_x.reshape(b, r * size, size), src_y.reshape(b, r * size, size))  # [B, C, R*S, S]
    return out.view(b, c, r, size, size).transpose(1, 2).reshape(b * r, c, size, size)


def rotate(x: torch.Tensor, angles: torch.Tensor, pivot: tuple[float, float]) -> torch.Tensor:
    """Rotate images about ``pivot = (u, v)``; row ``b*R + r`` of ``x [B*R, C, H, W]`` by ``angles[r]``.

    Returns a tensor shaped like ``x``. (Repeat a ``[B, ...]`` batch with
    ``repeat_interleave(R, 0)`` first.) Rotating by ``-a`` undoes ``a`` up to resampling.
    """
    r = angles.shape[0]
    n, _, h, w = x.shape
    if n % r:
        raise ValueError(f"rotate: {n} images is not a multiple of {r} angles")
    work = torch.float64 if x.dtype == torch.float64 else torch.float32
    ys = torch.arange(h, device=x.device, dtype=work) - float(pivot[0])
    xs = torch.arange(w, device=x.device, dtype=work) - float(pivot[1])
    dy, dx = torch.meshgrid(ys, xs, indexing="ij")
    cos = torch.cos(angles.to(device=x.device, dtype=work)).view(r, 1, 1)
    sin = torch.sin(angles.to(device=x.device, dtype=work)).view(r, 1, 1)
    src_x = (float(pivot[1]) + cos * dx - sin * dy).repeat(n // r, 1, 1)  # row b*R + r
    src_y = (float(pivot[0]) + sin * dx + cos * dy).repeat(n // r, 1, 1)
    return _sample(x, src_x, src_y)


def pad_to(x: torch.Tensor, top: int, bottom: int, left: int, right: int) -> torch.Tensor:
    """Zero padding of the last two dimensions."""
    if top == bottom == left == right == 0:
        return x
    return F.pad(x, (left, right, top, bottom))


def crop_center(x: torch.Tensor, top: int, left: int, h: int, w: int) -> torch.Tensor:
    return x[..., top:top + h, left:left + w]
