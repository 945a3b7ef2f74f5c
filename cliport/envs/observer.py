"""What the cameras see of a scene, in one place: the policy's observation (three D415 cameras
fused into the 320x160 top-down color and height maps), the privileged top-down view the
oracles read (E.7), and the cells under each object.

An :class:`Observer` belongs to one environment's PyBullet client and renderer. The cameras'
back-projection follows where that renderer samples its pixels (``cameras.for_renderer``).
The privileged view is rendered at most once per scene state (:meth:`Observer.moved` marks
the scene changed); footprints come from the objects' geometry, never from a rendering, so
they are the same under every renderer.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..geometry import IMAGE_SHAPE, TASK_BOUNDS
from . import cameras, footprint, heightmap

__all__ = ["Observer"]


class Observer:
    """The observations of the scene in ``client``, drawn with ``renderer`` ('tiny' or 'egl')
    whose ``getCameraImage`` flag is ``flag``."""

    def __init__(self, client, renderer: str, flag: int):
        self.client = client
        self.flag = flag
        self.cameras = tuple(cameras.for_renderer(cam, renderer) for cam in cameras.REALSENSE_D415)
        self.oracle_camera = cameras.for_renderer(cameras.ORACLE, renderer)
        self.last_cameras: list[dict[str, Any]] | None = None
        self.new_scene()

    def new_scene(self) -> None:
        """Forget what was seen of the previous scene."""
        self._true_image = None
        self._footprints: dict[int, tuple] = {}

    def moved(self) -> None:
        """The scene changed (a simulation step, a new object): the privileged view is stale."""
        self._true_image = None

    def render_cameras(self, rng: np.random.Generator | None = None) -> list[dict[str, Any]]:
        """Raw images of the three D415 cameras: ``[{name, color, depth, segmentation}]``
        (``rng`` draws the cameras' noise where they have any)."""
        out = []
        for cam in self.cameras:
            color, depth, seg = cameras.render(self.client, cam, self.flag, rng=rng)
            out.append({"name": cam.name, "color": color, "depth": depth, "segmentation": seg})
        return out

    def observe(self, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        """The policy's observation ``{"color": uint8 [320, 160, 3], "height": float32 [320, 160]}``;
        the camera images it was fused from are kept in :attr:`last_cameras`."""
        images = self.render_cameras(rng)
        color, height = heightmap.fused_heightmap([(im["color"], im["depth"]) for im in images], self.cameras)
        self.last_cameras = images
        return {"color": color, "height": height}

    def true_image(self):
        """Privileged top-down view (E.7): ``(color uint8, height float32, mask int32)`` over
        the task bounds, from the oracle camera; ``mask`` holds body ids (cells no point
        reaches hold 0)."""
        if self._true_image is None:
            color, depth, seg = cameras.render(self.client, self.oracle_camera, self.flag)
            points = heightmap.world_points(depth, self.oracle_camera)
            channels = np.concatenate([color.astype(np.int32), seg[..., None]], axis=-1)
            height, values, _ = heightmap.reconstruct(points, channels, TASK_BOUNDS)
            self._true_image = (values[..., :3].astype(np.uint8), height, values[..., 3].astype(np.int32))
        return self._true_image

    def footprint(self, body: int, source: tuple[str | None, float] = (None, 1.0)) -> np.ndarray:
        """bool [320, 160] over the task bounds: the cells under ``body``'s visual shapes at its
        current pose (``footprint.body_footprint``; ``source`` is the URDF and scale it was
        loaded from). Cached per pose; bodies with joints are recomputed every call."""
        pose = self.client.getBasePositionAndOrientation(body)
        key = (tuple(pose[0]), tuple(pose[1]))
        cached = self._footprints.get(body)
        if cached is None or cached[0] != key or self.client.getNumJoints(body) > 0:
            urdf, scale = source
            cached = (key, footprint.body_footprint(self.client, body, TASK_BOUNDS, urdf=urdf, scale=scale))
            self._footprints[body] = cached
        return cached[1]

    def occupied_cells(self, bodies, sources: dict[int, tuple[str, float]]) -> np.ndarray:
        """bool [320, 160]: the cells under any of ``bodies`` (see :meth:`footprint`)."""
        out = np.zeros(IMAGE_SHAPE, dtype=bool)
        for body in bodies:
            out |= self.footprint(body, sources.get(body, (None, 1.0)))
        return out

    def front_frame(self) -> np.ndarray:
        """RGB frame (480 x 640) of the front camera."""
        color, _, _ = cameras.render(self.client, self.cameras[0], self.flag, segmentation=False)
        return color
