"""SE(2) data augmentation of heightmap images and their pick/place pixel labels.

The transform follows the original (``perturb`` in Transporter/CLIPort): a rotation
``theta ~ N(0, theta_sigma)`` about the image centre (pivot ``(x, y) = (W/2, H/2) = (80, 160)``)
followed by a translation ``(tx, ty) ~ N(0, min(H, W) / 6)`` per axis, in homogeneous
``(x = column, y = row)`` coordinates::

    M = T(pivot) . [[cos -sin tx], [sin cos ty], [0 0 1]] . T(-pivot)

Parameters are resampled until every label pixel, transformed, stays inside the image both
unrounded and rounded. The image is warped bilinearly (``nearest`` reproduces Ravens) with a zero
border, like ``cv2.warpAffine(INTER_LINEAR, BORDER_CONSTANT)``; new labels are the rounded
transformed pixels; rotation labels are unchanged (the place angle is relative to the pick).

Per task the augmentation can be switched off or narrowed (``rotation=False`` keeps
left/right instructions meaningful, a smaller ``theta_sigma`` limits it).
"""
from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from cliport.geometry import IMAGE_SHAPE

__all__ = ["AugmentConfig", "Transform", "sample_transform", "transform_pixel", "warp", "warp_array", "transform_matrix"]


@dataclass(frozen=True)
class AugmentConfig:
    """SE(2) augmentation settings. ``AugmentConfig.coerce(x)`` accepts bool, dict or None."""

    enabled: bool = True
    #: standard deviation of the rotation, degrees (the original's 60)
    theta_sigma: float = 60.0
    #: standard deviation of the translation per axis, pixels; None = min(H, W) / 6
    translation_sigma: float | None = None
    rotation: bool = True
    translation: bool = True
    #: resampling attempts before giving up and leaving the sample untransformed
    max_tries: int = 1000
    interpolation: str = "bilinear"

    def __post_init__(self):
        if self.interpolation not in ("bilinear", "nearest"):
            raise ValueError(f"augment.interpolation: expected 'bilinear' or 'nearest', got {self.interpolation!r}")
        if self.theta_sigma < 0 or (self.translation_sigma is not None and self.translation_sigma < 0):
            raise ValueError("augment: sigmas must be >= 0")
        if self.max_tries < 1:
            raise ValueError(f"augment.max_tries must be >= 1, got {self.max_tries}")

    @classmethod
    def coerce(cls, value: Any, where: str = "augment") -> "AugmentConfig":
        if isinstance(value, AugmentConfig):
            return value
        if value is None or value is False:
            return cls(enabled=False)
        if value is True:
            return cls()
        if isinstance(value, dict):
            names = [f.name for f in dataclasses.fields(cls)]
            for key in value:
                if key not in names:
                    hint = difflib.get_close_matches(key, names, n=1)
                    raise ValueError(f"{where}: unknown option {key!r}" + (f"; did you mean {hint[0]!r}?" if hint else ""))
            return cls(**value)
        raise TypeError(f"{where}: expected bool, dict or AugmentConfig, got {type(value).__name__}")


def transform_matrix(theta: float, trans: Sequence[float], pivot: Sequence[float]) -> np.ndarray:
    """3x3 homogeneous transform in (x = column, y = row) pixel coordinates."""
    px, py = pivot
    c, s = math.cos(theta), math.sin(theta)
    to_pivot = np.array([[1.0, 0.0, px], [0.0, 1.0, py], [0.0, 0.0, 1.0]])
    rot = np.array([[c, -s, trans[0]], [s, c, trans[1]], [0.0, 0.0, 1.0]])
    from_pivot = np.array([[1.0, 0.0, -px], [0.0, 1.0, -py], [0.0, 0.0, 1.0]])
    return to_pivot @ rot @ from_pivot


def transform_pixel(matrix: np.ndarray, pixel: Sequence[float]) -> tuple[float, float]:
    """Apply ``matrix`` to a (u = row, v = column) pixel; returns the unrounded (u, v)."""
    u, v = float(pixel[0]), float(pixel[1])
    x, y, _ = matrix @ np.array([v, u, 1.0])
    return float(y), float(x)


@dataclass
class Transform:
    matrix: np.ndarray  # 3x3, maps input pixels to output pixels
    theta: float
    trans: tuple[float, float]
    pixels: list[tuple[int, int]]  # transformed, rounded (u, v) labels
    tries: int
    identity: bool = False


def _inside(p: tuple[float, float], shape) -> bool:
    return 0 <= p[0] < shape[0] and 0 <= p[1] < shape[1]


def sample_transform(
    rng: np.random.Generator,
    pixels: Sequence[Sequence[int]],
    config: AugmentConfig = AugmentConfig(),
    shape: tuple[int, int] = IMAGE_SHAPE,
) -> Transform:
    """Draw an SE(2) transform that keeps every pixel of ``pixels`` in frame.

    If no draw succeeds within ``config.max_tries`` (or augmentation is disabled), returns the
    identity with the pixels unchanged.
    """
    h, w = shape
    pivot = (w / 2.0, h / 2.0)
    trans_sigma = min(h, w) / 6.0 if config.translation_sigma is None else float(config.translation_sigma)
    if config.enabled:
        for tries in range(1, config.max_tries + 1):
            theta = float(rng.normal(0.0, math.radians(config.theta_sigma))) if config.rotation else 0.0
            trans = tuple(float(t) for t in rng.normal(0.0, trans_sigma, size=2)) if config.translation else (0.0, 0.0)
            m = transform_matrix(theta, trans, pivot)
            new, ok = [], True
            for p in pixels:
                q = transform_pixel(m, p)
                r = (int(np.round(q[0])), int(np.round(q[1])))
                if not (_inside(q, shape) and _inside(r, shape)):
                    ok = False
                    break
                new.append(r)
            if ok:
                return Transform(m, theta, trans, new, tries)
    return Transform(np.eye(3), 0.0, (0.0, 0.0), [(int(p[0]), int(p[1])) for p in pixels], 0, identity=True)


_GRIDS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _base_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    key = (h, w)
    if key not in _GRIDS:
        ys, xs = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        _GRIDS[key] = (xs, ys)
    return _GRIDS[key]


def warp_array(image: np.ndarray, matrix: np.ndarray, interpolation: str = "bilinear") -> np.ndarray:
    """numpy version of :func:`warp` for ``[C, H, W]`` or ``[N, C, H, W]`` arrays.

    Single-threaded on purpose: it runs inside data-loading code next to a training process
    that owns the CPU threads.
    """
    if interpolation not in ("bilinear", "nearest"):
        raise ValueError(f"interpolation must be 'bilinear' or 'nearest', got {interpolation!r}")
    lead = image.shape[:-2]
    h, w = image.shape[-2:]
    # a one-pixel zero frame: every source position outside the image reads from it
    padded = np.zeros((int(np.prod(lead, dtype=np.int64)), h + 2, w + 2), dtype=np.float32)
    padded[:, 1:-1, 1:-1] = image.reshape(-1, h, w)
    flat = padded.reshape(padded.shape[0], -1)
    inv = np.linalg.inv(matrix)
    xs, ys = _base_grid(h, w)
    sx = (inv[0, 0] * xs + inv[0, 1] * ys + inv[0, 2]).reshape(-1)
    sy = (inv[1, 0] * xs + inv[1, 1] * ys + inv[1, 2]).reshape(-1)
    wp = w + 2
    if interpolation == "nearest":
        ix = np.clip(np.floor(sx + 0.5), -1, w).astype(np.int64) + 1
        iy = np.clip(np.floor(sy + 0.5), -1, h).astype(np.int64) + 1
        out = np.take(flat, iy * wp + ix, axis=1)
    else:
        x0, y0 = np.floor(sx), np.floor(sy)
        fx, fy = (sx - x0).astype(np.float32), (sy - y0).astype(np.float32)
        # corners outside the frame read the zero border; their weight then does not matter
        xa = np.clip(x0, -1, w).astype(np.int64) + 1
        xb = np.clip(x0 + 1, -1, w).astype(np.int64) + 1
        ya = np.clip(y0, -1, h).astype(np.int64) * wp + wp
        yb = np.clip(y0 + 1, -1, h).astype(np.int64) * wp + wp
        gx = 1.0 - fx
        out = np.take(flat, ya + xa, axis=1) * (gx * (1.0 - fy))
        out += np.take(flat, ya + xb, axis=1) * (fx * (1.0 - fy))
        out += np.take(flat, yb + xa, axis=1) * (gx * fy)
        out += np.take(flat, yb + xb, axis=1) * (fx * fy)
    out = out.reshape(*lead, h, w)
    if not np.issubdtype(image.dtype, np.floating):
        return np.clip(np.rint(out), 0, np.iinfo(image.dtype).max).astype(image.dtype)
    return out.astype(image.dtype, copy=False)


def warp(image, matrix: np.ndarray, interpolation: str = "bilinear"):
    """Warp ``[C, H, W]`` or ``[N, C, H, W]`` so that input pixel p lands on ``matrix @ p``.

    Output pixel q samples the input at ``matrix^-1 @ q`` (pixel centres at integer
    coordinates, bilinear or nearest), with zeros outside the input, like
    ``cv2.warpAffine(..., BORDER_CONSTANT)``. Takes and returns a numpy array or a (CPU) torch
    tensor of the input's dtype.
    """
    if isinstance(image, torch.Tensor):
        if np.allclose(matrix, np.eye(3)):
            return image.clone()
        return torch.from_numpy(warp_array(image.detach().cpu().numpy(), matrix, interpolation))
    if np.allclose(matrix, np.eye(3)):
        return np.array(image, copy=True)
    return warp_array(np.asarray(image), matrix, interpolation)
