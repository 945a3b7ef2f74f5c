"""Camera models and rendering (C.4, C.5).

``REALSENSE_D415`` are the three noiseless 640x480 cameras (front, left, right) whose images are
fused into the observation; ``ORACLE`` is the privileged top-down camera used by the scripted
expert and for pose sampling. ``render(client, camera, renderer)`` returns color, depth and the
segmentation (object ids) of one camera.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..geometry import IMAGE_SHAPE, PIXEL_SIZE, TASK_BOUNDS


@dataclass(frozen=True)
class Camera:
    """A pinhole camera. ``image_size`` is (H, W); ``intrinsics`` (fx, fy, cx, cy) in pixels;
    ``position`` in metres; ``rotation`` an (x, y, z, w) quaternion; ``zrange`` (near, far)."""

    name: str
    image_size: tuple[int, int]
    intrinsics: tuple[float, float, float, float]
    position: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    zrange: tuple[float, float] = (0.01, 10.0)
    noise: bool = False
    shadow: int = 1
    #: where in its pixel the renderer samples the scene, (x, y) in pixels from the pixel's
    #: top-left corner: (0.5, 0.5) for EGL; TinyRenderer samples at (0, 1), i.e. the corner of
    #: the image flipped upside down (see ``for_renderer``)
    sample_offset: tuple[float, float] = (0.5, 0.5)
    _cache: dict = field(default_factory=dict, compare=False, hash=False, repr=False)

    def rotation_matrix(self) -> np.ndarray:
        x, y, z, w = self.rotation
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )

    def matrices(self) -> tuple[list[float], list[float]]:
        """PyBullet (view, projection) matrices, as the original ``render_camera``."""
        if "matrices" not in self._cache:
            rot = self.rotation_matrix()
            look = rot @ np.array([0.0, 0.0, 1.0])
            up = rot @ np.array([0.0, -1.0, 0.0])
            eye = np.array(self.position, dtype=np.float64)
            view = _view_matrix(eye, eye + look, up)
            h, w = self.image_size
            fy = self.intrinsics[1]
            fovy = 2.0 * math.degrees(math.atan((h / 2.0) / fy))
            proj = _projection_matrix(fovy, w / h, *self.zrange)
            self._cache["matrices"] = (view, proj)
        return self._cache["matrices"]

    def rays(self) -> np.ndarray:
        """[H, W, 3] world-frame vectors r such that the point seen at a pixel with depth d
        (distance along the optical axis) is ``position + d * r``. Pixel (row py, column px) is
        sampled at (px + ox, py + oy), ``(ox, oy) = sample_offset``."""
        if "rays" not in self._cache:
            h, w = self.image_size
            fx, fy, cx, cy = self.intrinsics
            ox, oy = self.sample_offset
            px, py = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            cam = np.stack([(px + ox - cx) / fx, (py + oy - cy) / fy, np.ones_like(px)], axis=-1)
            self._cache["rays"] = cam @ self.rotation_matrix().T
        return self._cache["rays"]


def _normalize(v):
    return v / np.linalg.norm(v)


def _view_matrix(eye, target, up) -> list[float]:
    # Same as pybullet.computeViewMatrix (column-major 4x4), computed here so no client is needed.
    f = _normalize(target - eye)
    s = _normalize(np.cross(f, _normalize(up)))
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[0, 3], m[1, 3], m[2, 3] = -s @ eye, -u @ eye, f @ eye
    return [float(x) for x in m.T.reshape(-1)]


def _projection_matrix(fovy_deg, aspect, near, far) -> list[float]:
    # Same as pybullet.computeProjectionMatrixFOV (column-major).
    t = 1.0 / math.tan(math.radians(fovy_deg) / 2.0)
    m = np.zeros((4, 4))
    m[0, 0] = t / aspect
    m[1, 1] = t
    m[2, 2] = (near + far) / (near - far)
    m[2, 3] = 2.0 * near * far / (near - far)
    m[3, 2] = -1.0
    return [float(x) for x in m.T.reshape(-1)]


def _quat_from_euler(roll, pitch, yaw):
    # pybullet.getQuaternionFromEuler convention (extrinsic x, y, z)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


_D415_SIZE = (480, 640)
_D415_INTRINSICS = (450.0, 450.0, 320.0, 240.0)
# Near and far planes of the D415 cameras. The original used (0.01, 10). PyBullet's EGL plugin
# renders into a 16-bit depth buffer, where a 1 cm near plane quantises depth on the far half of
# the table to 1.5-4 mm, more than the plate's 0.2 mm above the heightmap's z >= 0 cut; a 5 cm
# near plane brings the error under 0.15 mm. TinyRenderer (float depth) gives the same images
# with either value; from about 7 cm its shadow test darkens the whole table. Nothing comes
# closer than 0.3 m to a camera.
_D415_ZRANGE = (0.05, 10.0)

#: The three RealSense D415 cameras (front, left, right) of C.4, noiseless.
REALSENSE_D415 = (
    Camera("front", _D415_SIZE, _D415_INTRINSICS, (1.0, 0.0, 0.75), _quat_from_euler(math.pi / 4, math.pi, -math.pi / 2), _D415_ZRANGE),
    Camera("left", _D415_SIZE, _D415_INTRINSICS, (0.0, 0.5, 0.75), _quat_from_euler(math.pi / 4.5, math.pi, math.pi / 4), _D415_ZRANGE),
    Camera("right", _D415_SIZE, _D415_INTRINSICS, (0.0, -0.5, 0.75), _quat_from_euler(math.pi / 4.5, math.pi, 3 * math.pi / 4), _D415_ZRANGE),
)


def _oracle_camera(sample_offset=(0.5, 0.5)) -> Camera:
    # A near-orthographic camera 1000 m above the workspace centre whose pixels are exactly the
    # heightmap cells: image rows run along world +y, columns along world -x, one pixel per
    # 3.125 mm cell, so every pixel's sample projects onto one cell centre. A renderer that
    # samples elsewhere in the pixel than its centre gets the camera moved by the difference, so
    # its samples still fall on cell centres (on cell borders they would be binned at random).
    rows, cols = IMAGE_SHAPE
    dist = 1000.0
    f = dist / PIXEL_SIZE
    ox, oy = sample_offset
    centre = ((TASK_BOUNDS[0, 0] + TASK_BOUNDS[0, 1]) / 2, (TASK_BOUNDS[1, 0] + TASK_BOUNDS[1, 1]) / 2)
    # camera axes in the world: x_cam = -x, y_cam = +y, z_cam = -z (rotation of pi about y)
    rotation = (0.0, 1.0, 0.0, 0.0)
    position = (centre[0] + (ox - 0.5) * PIXEL_SIZE, centre[1] - (oy - 0.5) * PIXEL_SIZE, dist)
    return Camera(
        "oracle", (rows, cols), (f, f, cols / 2.0, rows / 2.0), position, rotation,
        zrange=(dist - 0.3, dist + 1.0), shadow=0, sample_offset=tuple(sample_offset),
    )


#: The privileged top-down camera (see ``_oracle_camera``).
ORACLE = _oracle_camera()


#: pixel sample positions of the two renderers (measured: footprints computed from geometry
#: match the rendered segmentation to within 3 of 10,600 cells only with these)
SAMPLE_OFFSETS = {"egl": (0.5, 0.5), "tiny": (0.0, 1.0)}

#: Direction towards the light, given to every render: TinyRenderer's own default for a z-up
#: world (what the original's images were lit by), so that the EGL plugin, whose default light
#: stands elsewhere, casts the robot's shadows where the original's fall. TinyRenderer's images
#: are unchanged by it; EGL honours the direction only (not the ambient, diffuse or specular
#: coefficients), so its shadows stay harder than TinyRenderer's.
LIGHT_DIRECTION = (-50.0, 30.0, 100.0)


def for_renderer(camera: Camera, renderer: str) -> Camera:
    """``camera`` with the pixel sample positions of ``renderer`` ('egl' or 'tiny'), so that
    back-projected pixels land where that renderer looked."""
    from dataclasses import replace

    if renderer not in SAMPLE_OFFSETS:
        raise ValueError(f"renderer must be one of {sorted(SAMPLE_OFFSETS)}, got {renderer!r}")
    if camera.name == ORACLE.name:
        return _oracle_camera(SAMPLE_OFFSETS[renderer])
    return replace(camera, sample_offset=SAMPLE_OFFSETS[renderer], _cache={})


def render(client, camera: Camera, renderer: int, *, segmentation: bool = True, rng: np.random.Generator | None = None,
           **lighting):
    """Render ``camera``: returns ``(color uint8 [H,W,3], depth float32 [H,W] metres along the
    optical axis, segmentation int32 [H,W] body ids, -1 for none)``. ``lighting`` replaces
    ``getCameraImage``'s lighting options (``lightDirection``, ``lightColor``, ``shadow``, ...;
    measurements only: the environment never passes any)."""
    view, proj = camera.matrices()
    h, w = camera.image_size
    flags = client.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if segmentation else client.ER_NO_SEGMENTATION_MASK
    _, _, rgba, zbuf, seg = client.getCameraImage(
        **{"width": w, "height": h, "viewMatrix": view, "projectionMatrix": proj, "shadow": camera.shadow, "flags": flags,
           "renderer": renderer, "lightDirection": LIGHT_DIRECTION, **lighting},
    )
    color = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()
    zbuf = np.asarray(zbuf, dtype=np.float64).reshape(h, w)
    near, far = camera.zrange
    depth = (2.0 * near * far / (far + near - (2.0 * zbuf - 1.0) * (far - near))).astype(np.float32)
    if segmentation:
        seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
        seg = np.where(seg < 0, -1, seg & ((1 << 24) - 1)).astype(np.int32)
    else:
        seg = None
    if camera.noise:
        if rng is None:
            raise ValueError(f"camera {camera.name!r} has noise on but no random generator was given")
        color = np.clip(color.astype(np.float64) + rng.normal(0, 3, color.shape), 0, 255).astype(np.uint8)
        depth = (depth + rng.normal(0, 0.003, depth.shape)).astype(np.float32)
    return color, depth, seg
