"""How the images of two renderers compare: the measures behind the default renderer.

The original benchmark's images came from PyBullet's TinyRenderer; the EGL plugin renders about
5x faster but shades objects its own way. These functions measure the difference on what a
policy sees (the fused top-down colour map) and what each lighting option of ``getCameraImage``
changes under a renderer. ``bench/bench_renderers.py`` prints them for every task;
``tests/test_observations.py`` checks the default renderer against them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["OBJECT_HEIGHT", "LIGHTING_OPTIONS", "colour_difference", "near_colour_pixels", "target_square_pixels",
           "lighting_sensitivity"]

#: Heightmap cells higher than this (metres) are object cells; the rest are the table's.
OBJECT_HEIGHT = 0.003

#: One changed value per lighting option of ``getCameraImage`` (against the defaults every render
#: uses: ``cameras.LIGHT_DIRECTION``, the camera's ``shadow``, PyBullet's own coefficients).
LIGHTING_OPTIONS = {
    "lightDirection": (50.0, -30.0, 100.0),
    "lightColor": (1.0, 0.5, 0.5),
    "lightDistance": 10.0,
    "lightAmbientCoeff": 0.2,
    "lightDiffuseCoeff": 0.9,
    "lightSpecularCoeff": 0.5,
    "shadow": 1,
}


def colour_difference(obs: dict, reference: dict) -> dict:
    """Mean absolute colour difference (0-255 levels, over pixels and channels) of ``obs``
    against ``reference`` (two observations of the same scene): on object cells (the
    reference's height above :data:`OBJECT_HEIGHT`) and on table cells, and the objects'
    brightness ratio (mean level of ``obs`` over the reference's)."""
    height = np.asarray(reference["height"])
    a = np.asarray(obs["color"], dtype=np.float64)
    b = np.asarray(reference["color"], dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"colour maps of different shapes: {a.shape} and {b.shape}")
    diff = np.abs(a - b).mean(axis=-1)
    objects = height > OBJECT_HEIGHT
    table = ~objects
    ratio = float(a[objects].mean() / b[objects].mean()) if objects.any() and b[objects].mean() > 0 else float("nan")
    return {"object": float(diff[objects].mean()) if objects.any() else 0.0,
            "table": float(diff[table].mean()) if table.any() else 0.0,
            "object_cells": int(objects.sum()), "brightness": ratio}


def near_colour_pixels(color: np.ndarray, rgb: tuple[float, float, float], tolerance: float = 40.0) -> int:
    """Cells of the colour map ``color`` (uint8 [H, W, 3]) within ``tolerance`` levels of ``rgb``
    (0-1 floats) on every channel."""
    target = np.asarray(rgb, dtype=np.float64) * 255.0
    return int((np.abs(np.asarray(color, dtype=np.float64) - target).max(axis=-1) < tolerance).sum())


def target_square_pixels(obs: dict, lang_goal: str) -> int:
    """separating-piles: colour-map cells within 40 levels of the target square's nominal colour
    (the square the instruction names). The original's first observations show 170-235."""
    import re

    from .task import COLORS

    m = re.search(r"into the (\w+) square", lang_goal)
    if m is None or m.group(1) not in COLORS:
        raise ValueError(f"no target square colour in the instruction {lang_goal!r}")
    return near_colour_pixels(obs["color"], COLORS[m.group(1)])


def lighting_sensitivity(env, options: dict | None = None) -> dict[str, float]:
    """For each lighting option (default :data:`LIGHTING_OPTIONS`): the mean absolute change
    (0-255 levels) of the front camera's colour image of ``env``'s current scene when that
    option alone takes its value, under ``env``'s renderer. 0.0 means the renderer ignores it."""
    from . import cameras

    cam = env.cameras[0]

    def image(**changes) -> np.ndarray:
        color, _, _ = cameras.render(env.client, cam, env._render_flag, segmentation=False, **changes)
        return color.astype(np.float64)

    base = image()
    out = {}
    for name, value in (LIGHTING_OPTIONS if options is None else options).items():
        if name == "shadow":
            value = 1 - int(cam.shadow)
        out[name] = float(np.abs(image(**{name: value}) - base).mean())
    return out
