"""The renderers of the environment: which one draws, loading it, the EGL plugin's lifetime in a
process, and how the images of two renderers compare (the measures behind the default).

The original benchmark's images came from PyBullet's TinyRenderer; the EGL plugin renders about
5x faster but shades objects its own way. :func:`default_renderer` picks the renderer of an
environment built without one; :func:`load` sets one up on a PyBullet client and :func:`release`
hands the client back. The comparison functions measure the difference on what a policy sees
(the fused top-down colour map) and what each lighting option of ``getCameraImage`` changes
under a renderer. ``bench/bench_renderers.py`` prints them for every task;
``tests/test_observations.py`` checks the default renderer against them.
"""
from __future__ import annotations

import atexit
import importlib.util
import os
from typing import Any

import numpy as np
import pybullet

from cliport.io import quiet_native_output

__all__ = ["RENDERERS", "DEFAULT_RENDERER", "RENDERER_VARIABLE", "default_renderer", "load", "release",
           "OBJECT_HEIGHT", "LIGHTING_OPTIONS", "colour_difference", "near_colour_pixels",
           "target_square_pixels", "lighting_sensitivity"]

RENDERERS = ("auto", "egl", "tiny")
#: The renderer when none is named: TinyRenderer, whose images are the original benchmark's (the
#: original asked for the hardware renderer without loading the EGL plugin, so PyBullet drew
#: with TinyRenderer). EGL renders about 5x faster per observation but shades objects differently, and none of its
#: lighting options but the light direction changes its images (bench/bench_renderers.py,
#: docs/deviations.md "Renderer"), so it is a speed option a user names.
DEFAULT_RENDERER = "tiny"
#: Environment variable that names the renderer for environments built without one (e.g. a
#: whole test run or a cluster job on EGL); an explicit ``renderer`` argument wins over it.
RENDERER_VARIABLE = "CLIPORT_RENDERER"


def default_renderer() -> str:
    """The renderer of an environment built without one: ``$CLIPORT_RENDERER`` when it is set,
    else :data:`DEFAULT_RENDERER` ('tiny', the original benchmark's images)."""
    choice = os.environ.get(RENDERER_VARIABLE, "").strip() or DEFAULT_RENDERER
    if choice not in RENDERERS:
        raise ValueError(f"environment variable {RENDERER_VARIABLE}={choice!r}: must be one of {RENDERERS}")
    return choice

# The EGL plugin keeps process-wide state: disconnecting one client that loaded it breaks
# rendering in every other such client. A closed environment's client is therefore emptied
# and kept until the last EGL client of the process closes, and then they all disconnect.
_EGL_OPEN: set[int] = set()
_EGL_DEFERRED: list = []
#: The clients of every environment that loaded the EGL plugin and is not yet closed (by env id).
_EGL_CLIENTS: dict[int, Any] = {}


@atexit.register
def _close_egl_clients() -> None:
    """Disconnect what is left of the EGL clients at exit, quietly: left to PyBullet's own
    clean-up, every process ended by printing "Destroy EGL OpenGL window."."""
    for client in _EGL_DEFERRED + list(_EGL_CLIENTS.values()):
        _disconnect(client)
    _EGL_DEFERRED.clear()
    _EGL_CLIENTS.clear()
    _EGL_OPEN.clear()


def load(client, choice: str, owner: int) -> tuple[str, int]:
    """Set up renderer ``choice`` ('auto', 'egl' or 'tiny') on ``client`` for the environment
    ``owner`` (its id); returns the renderer's name and its ``getCameraImage`` flag. 'auto'
    falls back to TinyRenderer when the EGL plugin does not load; 'egl' raises."""
    if choice in ("auto", "egl"):
        plugin = None
        spec = importlib.util.find_spec("eglRenderer")
        if spec is not None and spec.origin:
            with quiet_native_output():
                plugin = client.loadPlugin(spec.origin, "_eglRendererPlugin")
                if plugin is not None and plugin >= 0:  # the first two renders print the GL vendor
                    for _ in range(2):
                        client.getCameraImage(1, 1, renderer=pybullet.ER_BULLET_HARDWARE_OPENGL)
        if plugin is not None and plugin >= 0:
            _EGL_OPEN.add(owner)
            _EGL_CLIENTS[owner] = client
            return "egl", pybullet.ER_BULLET_HARDWARE_OPENGL
        if choice == "egl":
            raise RuntimeError("the EGL renderer plugin of the pybullet wheel could not be loaded")
    return "tiny", pybullet.ER_TINY_RENDERER


def release(client, renderer: str, owner: int) -> None:
    """The environment ``owner`` is done with ``client``: disconnect it, or, under EGL while
    other EGL environments of the process are open, empty it and keep it until the last closes."""
    if renderer != "egl":
        _disconnect(client)
        return
    _EGL_OPEN.discard(owner)
    _EGL_CLIENTS.pop(owner, None)
    if _EGL_OPEN:
        try:
            client.resetSimulation()
        except Exception:
            pass
        _EGL_DEFERRED.append(client)
        return
    for other in _EGL_DEFERRED + [client]:
        _disconnect(other)
    _EGL_DEFERRED.clear()


def _disconnect(client) -> None:
    try:
        with quiet_native_output():  # "Destroy EGL OpenGL window."
            client.disconnect()
    except Exception:
        pass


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
        color, _, _ = cameras.render(env.client, cam, env.observer.flag, segmentation=False, **changes)
        return color.astype(np.float64)

    base = image()
    out = {}
    for name, value in (LIGHTING_OPTIONS if options is None else options).items():
        if name == "shadow":
            value = 1 - int(cam.shadow)
        out[name] = float(np.abs(image(**{name: value}) - base).mean())
    return out
