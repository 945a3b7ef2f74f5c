"""Orthographic top-down reconstruction of camera images (C.6).

Each camera pixel is back-projected to a world point; points inside the bounds are binned into
the 3.125 mm grid (row from y, column from x) and the highest point of a cell wins, giving a
heightmap (z - z_min) and the matching colormap. Cells no point reaches stay 0. Several
cameras are fused with ``fuse``: height is the maximum over cameras, color the mean over the
cameras that saw the cell.
"""
from __future__ import annotations

import numpy as np

from ..geometry import BOUNDS, PIXEL_SIZE
from .cameras import Camera


def grid_shape(bounds=BOUNDS, pixel_size: float = PIXEL_SIZE) -> tuple[int, int]:
    rows = int(round((bounds[1, 1] - bounds[1, 0]) / pixel_size))
    cols = int(round((bounds[0, 1] - bounds[0, 0]) / pixel_size))
    return rows, cols


def world_points(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """[H, W, 3] world coordinates of every pixel of a depth image of ``camera``."""
    return np.asarray(camera.position, dtype=np.float64) + depth[..., None].astype(np.float64) * camera.rays()


def reconstruct(points: np.ndarray, channels: np.ndarray, bounds=BOUNDS, pixel_size: float = PIXEL_SIZE):
    """Bin world ``points`` [..., 3] carrying ``channels`` [..., C] into the grid.

    Returns ``(height float32 [rows, cols], values [rows, cols, C] of channels' dtype,
    hit bool [rows, cols])``: for each cell the height above ``bounds[2, 0]`` and the channel
    values of its highest point, and whether any point fell into it. Points are kept when
    ``min <= coordinate < max`` on every axis.
    """
    pts = points.reshape(-1, 3)
    return _bin(pts[:, 0], pts[:, 1], pts[:, 2], channels.reshape(pts.shape[0], -1), bounds, pixel_size)


def _bin(x, y, z, vals, bounds, pixel_size):
    rows, cols = grid_shape(bounds, pixel_size)
    keep = (z >= bounds[2, 0]) & (z < bounds[2, 1])
    keep &= (x >= bounds[0, 0]) & (x < bounds[0, 1])
    keep &= (y >= bounds[1, 0]) & (y < bounds[1, 1])
    idx = np.flatnonzero(keep)
    x, y, z = x[idx], y[idx], z[idx]
    col = ((x - bounds[0, 0]) * (1.0 / pixel_size)).astype(np.int64)  # >= 0, so truncation is floor
    row = ((y - bounds[1, 0]) * (1.0 / pixel_size)).astype(np.int64)
    np.minimum(col, cols - 1, out=col)
    np.minimum(row, rows - 1, out=row)
    cell = row * cols + col
    h = z - bounds[2, 0]
    top = np.full(rows * cols, -np.inf, dtype=h.dtype)
    np.maximum.at(top, cell, h)
    winner = h >= top[cell]  # the highest point(s) of each cell
    out_vals = np.zeros((rows * cols, vals.shape[1]), dtype=vals.dtype)
    out_vals[cell[winner]] = vals[idx[winner]]
    hit = top > -np.inf
    height = np.where(hit, top, 0.0).astype(np.float32)
    return height.reshape(rows, cols), out_vals.reshape(rows, cols, -1), hit.reshape(rows, cols)


def camera_heightmap(color: np.ndarray, depth: np.ndarray, camera: Camera, bounds=BOUNDS, pixel_size: float = PIXEL_SIZE):
    """(height float32 [rows, cols], color uint8 [rows, cols, 3]) of one camera image."""
    rays = camera.rays()
    d = depth.astype(np.float64)
    px, py, pz = camera.position
    x = px + d * rays[..., 0]
    y = py + d * rays[..., 1]
    z = pz + d * rays[..., 2]
    height, colors, _ = _bin(x.reshape(-1), y.reshape(-1), z.reshape(-1), color.reshape(-1, color.shape[-1]), bounds, pixel_size)
    return height, colors


def fuse(heights: list[np.ndarray], colors: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Fuse per-camera heightmaps: height = max over cameras; color = mean over the cameras
    whose color at the cell is not all zero (C.6), rounded to uint8."""
    colors_a = np.stack([c.astype(np.float64) for c in colors])
    valid = colors_a.sum(axis=-1, keepdims=True) > 0
    count = np.maximum(valid.sum(axis=0), 1)
    color = np.round((colors_a * valid).sum(axis=0) / count).astype(np.uint8)
    height = np.max(np.stack(heights), axis=0).astype(np.float32)
    return color, height


def fused_heightmap(images, cameras, bounds=BOUNDS, pixel_size: float = PIXEL_SIZE):
    """``images`` = [(color, depth), ...] per camera -> (color uint8 [rows, cols, 3], height float32)."""
    hs, cs = [], []
    for (color, depth), cam in zip(images, cameras):
        h, c = camera_heightmap(color, depth, cam, bounds, pixel_size)
        hs.append(h)
        cs.append(c)
    return fuse(hs, cs)
