"""Workspace constants and conversions shared by the simulator, the datasets and the policies.

Heightmap images are indexed ``[row u, column v]``: a row is the world y axis and a column is
the world x axis, so the 320x160 image covers y in [-0.5, 0.5) and x in [0.25, 0.75) at
3.125 mm per pixel. Quaternions are ``(x, y, z, w)`` as in PyBullet.
"""
from __future__ import annotations

import math

import numpy as np

PIXEL_SIZE = 0.003125
#: Workspace bounds used by the policy and the datasets: rows are (x, y, z), columns (min, max).
BOUNDS = np.array([[0.25, 0.75], [-0.5, 0.5], [0.0, 0.28]], dtype=np.float64)
#: Bounds used by tasks for pose sampling and by the oracle view (z goes up to 0.3).
TASK_BOUNDS = np.array([[0.25, 0.75], [-0.5, 0.5], [0.0, 0.3]], dtype=np.float64)
#: (rows, cols) of the fused heightmap.
IMAGE_SHAPE = (320, 160)


def xyz_to_pix(position, bounds=BOUNDS, pixel_size: float = PIXEL_SIZE) -> tuple[int, int]:
    """World position -> (u, v) pixel (u = row from y, v = column from x), rounded."""
    u = int(round((position[1] - bounds[1, 0]) / pixel_size))
    v = int(round((position[0] - bounds[0, 0]) / pixel_size))
    return u, v


def pix_to_xyz(pixel, height: np.ndarray | float, bounds=BOUNDS, pixel_size: float = PIXEL_SIZE):
    """(u, v) pixel -> world (x, y, z). ``height`` is the heightmap (z read at the pixel) or a scalar."""
    u, v = int(pixel[0]), int(pixel[1])
    x = bounds[0, 0] + v * pixel_size
    y = bounds[1, 0] + u * pixel_size
    z = bounds[2, 0] + (float(height[u, v]) if np.ndim(height) == 2 else float(height))
    return (x, y, z)


def in_image(pixel, shape=IMAGE_SHAPE) -> bool:
    return 0 <= pixel[0] < shape[0] and 0 <= pixel[1] < shape[1]


def pixel_pose(pixel, height: np.ndarray | float, theta: float, bounds=BOUNDS) -> np.ndarray:
    """A policy's pixel and image rotation -> the world pose ``[x, y, z, yaw]`` (float64): the
    position from :func:`pix_to_xyz` on the heightmap, and yaw = -theta, the original's
    convention (rotations are taken about -z, B.5), not wrapped into (-pi, pi] (the original's
    policy did not wrap either; a yaw and the same yaw minus 2 pi are one rotation)."""
    return np.array([*pix_to_xyz(pixel, height, bounds), -float(theta)])


def quat_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """Rotation about world z by ``yaw`` radians as an (x, y, z, w) quaternion."""
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def yaw_from_quat(q) -> float:
    """Yaw (rotation about z) of an (x, y, z, w) quaternion, in (-pi, pi]."""
    x, y, z, w = (float(c) for c in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_multiply(a, b) -> tuple[float, float, float, float]:
    """Hamilton product a*b of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def rotation_index(theta: float, n_rotations: int) -> int:
    """Discrete rotation bin of an angle in radians: round(theta / (2 pi / k)) mod k."""
    return int(round(theta / (2.0 * math.pi / n_rotations))) % n_rotations


def rotation_angle(index: int, n_rotations: int) -> float:
    """Angle in radians of rotation bin ``index``."""
    return index * 2.0 * math.pi / n_rotations


def policy_image(color, height) -> np.ndarray:
    """The policy input ``[6, 320, 160]`` float32, channels first (the layout from the dataset
    to the network): RGB 0-255, then the height in metres three times (paper C.2).

    ``color`` is ``[320, 160, 3]`` (any numeric type), ``height`` ``[320, 160]`` in metres. The
    one builder of this image: the simulator's observations, stored episodes, training samples
    and ``Policy.act`` all come through here.
    """
    color = np.asarray(color)
    height = np.asarray(height, dtype=np.float32)
    if color.shape != (*IMAGE_SHAPE, 3) or height.shape != IMAGE_SHAPE:
        raise ValueError(f"observation shapes must be color {(*IMAGE_SHAPE, 3)} and height {IMAGE_SHAPE}, "
                         f"got {color.shape} and {height.shape}")
    out = np.empty((6, *IMAGE_SHAPE), dtype=np.float32)
    out[:3] = color.transpose(2, 0, 1)
    out[3:] = height[None]
    return out

