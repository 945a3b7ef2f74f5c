"""Figures of a scene that can be compared across simulators: what the first observation shows
(object cells and their connected pieces, colours, the table's height, empty cells) and what the
oracle does with the scene (success, actions).

Seeds give different scenes in two simulators, so these figures are compared as distributions
over scenes (means with 95 % intervals, :func:`summarize`), never seed by seed.
``bench/bench_original_scenes.py`` prints them for this simulator beside the original's
recorded first observations and oracle results.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..geometry import PIXEL_SIZE
from .renderers import OBJECT_HEIGHT

__all__ = ["MIN_PIECE_CELLS", "observation_figures", "bowl_figures", "oracle_figures", "summarize", "FIGURES"]

#: Connected object regions smaller than this many cells are rendering specks, not pieces.
MIN_PIECE_CELLS = 10

#: Every figure, in the order the bench prints them, with its unit.
FIGURES = {
    "oracle_success": "%", "actions": "per episode", "object_cells": "cells", "pieces": "count",
    "piece_cells": "cells (median piece)", "object_gray": "0-255", "table_gray": "0-255",
    "table_height_mm": "mm", "empty_cells": "%",
    "bowl_cells": "cells per bowl", "bowl_wall_cells": "cells at 10-30 mm per bowl", "bowl_floor_mm": "mm",
    "bowl_groove_mm": "mm", "bowl_wall_mm": "mm", "bowl_rim_mm": "mm",
}

#: Rings of a bowl, (inner, outer) radius in metres from its footprint's centre, for
#: :func:`bowl_figures`: the floor, the groove at the wall's foot, the middle of the sloped
#: wall, and the rim.
BOWL_RINGS = {"bowl_floor_mm": (0.0, 0.030), "bowl_groove_mm": (0.033, 0.039), "bowl_wall_mm": (0.042, 0.048),
              "bowl_rim_mm": (0.051, 0.055)}


def observation_figures(color, height) -> dict[str, float]:
    """The figures of one fused top-down observation (``color`` [320, 160, 3] in 0-255, ``height``
    [320, 160] metres): cells above :data:`OBJECT_HEIGHT` (object cells), their 8-connected
    pieces of at least :data:`MIN_PIECE_CELLS` cells (count and median size), the mean gray level
    of object and of table cells, the table's median height, and the share of cells no point
    reached (height and colour 0)."""
    from scipy import ndimage

    color = np.asarray(color, dtype=np.float64)
    height = np.asarray(height, dtype=np.float64)
    empty = (height == 0) & (color.sum(axis=-1) == 0)
    objects = height > OBJECT_HEIGHT
    table = ~empty & ~objects
    labels, n = ndimage.label(objects, structure=np.ones((3, 3), dtype=bool))
    sizes = np.bincount(labels.ravel())[1:] if n else np.zeros(0, dtype=np.int64)
    sizes = sizes[sizes >= MIN_PIECE_CELLS]
    gray = color.mean(axis=-1)
    figures = {
        "object_cells": float(objects.sum()),
        "pieces": float(sizes.size),
        "piece_cells": float(np.median(sizes)) if sizes.size else 0.0,
        "object_gray": float(gray[objects].mean()) if objects.any() else 0.0,
        "table_gray": float(gray[table].mean()) if table.any() else 0.0,
        "table_height_mm": 1000.0 * float(np.median(height[table])) if table.any() else 0.0,
        "empty_cells": 100.0 * float(empty.mean()),
    }
    figures.update(bowl_figures(height, (labels, n)))
    return figures


def bowl_figures(height, pieces=None) -> dict[str, float]:
    """The profile of the bowls in one height map (metres), averaged over its bowls; empty when
    it shows none. A bowl is an 8-connected piece of 700-1600 cells above :data:`OBJECT_HEIGHT`
    that rises to 25-45 mm (a block is 164 cells, a bowl about 1100); its centre is the centroid
    of its cells. Figures: cells of the piece (``bowl_cells``), cells within 7 cm of the centre
    between 10 and 30 mm high (``bowl_wall_cells``: the sloped inner wall), and the median
    height in each ring of :data:`BOWL_RINGS` (mm). ``pieces``: the ``(labels, count)`` of
    ``scipy.ndimage.label`` on those cells, when the caller has them already."""
    from scipy import ndimage

    height = np.asarray(height, dtype=np.float64)
    if pieces is None:
        pieces = ndimage.label(height > OBJECT_HEIGHT, structure=np.ones((3, 3), dtype=bool))
    labels, n = pieces
    if not n:
        return {}
    sizes = np.bincount(labels.ravel())
    tops = ndimage.maximum(height, labels, index=np.arange(n + 1))
    rows, cols = np.indices(height.shape)
    per_bowl = []
    for k in range(1, n + 1):
        if not (700 < sizes[k] < 1600 and 0.025 <= tops[k] <= 0.045):
            continue
        mask = labels == k
        radius = np.hypot(rows - rows[mask].mean(), cols - cols[mask].mean()) * PIXEL_SIZE
        near = radius < 0.07
        figures = {"bowl_cells": float(sizes[k]),
                   "bowl_wall_cells": float(((height > 0.010) & (height < 0.030) & near).sum())}
        for name, (r0, r1) in BOWL_RINGS.items():
            figures[name] = 1000.0 * float(np.median(height[(radius >= r0) & (radius < r1)]))
        per_bowl.append(figures)
    if not per_bowl:
        return {}
    return {name: float(np.mean([b[name] for b in per_bowl])) for name in per_bowl[0]}


def oracle_figures(env, seed: int) -> tuple[dict[str, float], dict[str, Any]]:
    """Reset ``env`` to scene ``seed`` and let its oracle play to the end (or the task's step
    limit): the first observation's figures with ``oracle_success`` (0 or 100) and ``actions``,
    and the first observation itself."""
    obs, info = env.reset(seed=int(seed))
    figures = observation_figures(obs["color"], obs["height"])
    actions = 0
    while actions < int(info["max_steps"]):
        action = env.oracle_action()
        if action is None:
            break
        _, _, terminated, truncated, info = env.step(action)
        actions += 1
        if terminated or truncated:
            break
    figures.update(oracle_success=100.0 if info.get("success") else 0.0, actions=float(actions))
    return figures, obs


def summarize(rows: Sequence[dict[str, float]], seed: int = 0) -> dict[str, dict[str, float]]:
    """Per figure over scenes: ``mean``, its 95 % interval (``low``, ``high``: Wilson for the
    oracle's success, a bootstrap of the mean otherwise; equal to the mean from one scene) and
    ``n`` scenes."""
    from cliport.intervals import mean_interval, score_interval

    out = {}
    for name in FIGURES:
        values = [float(r[name]) for r in rows if name in r]
        if not values:
            continue
        if name == "oracle_success":
            iv = score_interval(values, seed=seed)
            low, high = iv.low, iv.high
        elif len(values) >= 2:
            low, high = mean_interval(values, seed=seed)
        else:
            low = high = values[0]
        out[name] = {"mean": float(np.mean(values)), "low": low, "high": high, "n": len(values)}
    return out
