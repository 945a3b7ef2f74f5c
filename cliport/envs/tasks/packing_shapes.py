"""packing-shapes (the paper's packing-unseen-shapes): pack the named kitting shape into the
brown box (F.4).

Five distinct shapes lie on the table: shapes 0-13 in train mode, 14-19 in val/test (so the
evaluation shapes are never seen in training). Only the first one is named; the other four are
distractors. Colors are random and irrelevant (training colors in train mode, evaluation colors
otherwise). One action. As the original (and the paper's numbers), the score is 0 or 1: the
'zone' metric samples a single point at the shape's origin; ``zone_points="mesh"`` gives
partial credit for the share of a 2 cm grid over the shape's bounding box inside the box.
"""
from __future__ import annotations

import numpy as np

from .. import assets, kitting
from ..task import COLORS, Task, box_points, split_colors
from . import register

TEMPLATE = "pack the {obj} in the brown box"
OBJECT_SAMPLE_SIZE = (0.08, 0.08, 0.02)


def shape_points(index: int, spacing: float = 0.02) -> np.ndarray:
    """[3, N] sample points of a kitting shape in its body frame for the 'zone' metric: the grid
    of ``box_points`` over the shape's mesh bounding box (z from the bottom face up)."""
    allp = np.concatenate(kitting.shape_pieces(index)) * kitting.MESH_UNIT_XY
    lo, hi = allp.min(0), allp.max(0)
    height = kitting.MESH_HEIGHT_UNITS * kitting.OBJECT_SCALE[2]
    dims = (hi[0] - lo[0], hi[1] - lo[1], height)
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, height / 2])
    return box_points(dims, spacing) + centre[:, None]


@register("packing-shapes")  # the original code's id
@register("packing-unseen-shapes")  # the paper's name for the same task
class PackingShapes(Task):
    """Options: ``n_objects`` (5), ``container_xy`` ((0.10, 0.15): range of the box's sides),
    ``zone_points`` ("original", the default: the original's single point at the body origin,
    from the grid over the visual "dimensions" that PyBullet reports for a mesh, i.e. its scale,
    so a step scores 0 or 1; "mesh": partial credit over the 2 cm grid of the shape's bounding
    box)."""

    max_steps = 1
    #: the original's pick-and-place speed: with the 0/1 score a released shape dragged by 1-4 cm
    #: by the retreating tip stays in the box (oracle 3/3 at the original's 0.01 and 3/3 at 0.004,
    #: test seeds 0-2), so the kitting tasks' slower carry is not needed here;
    #: ``primitive_options={"speed": 0.004}`` restores it
    primitive_options: dict = {}
    completion = "done packing shapes."
    n_objects: int = 5
    container_xy: tuple = (0.10, 0.15)
    container_height: float = 0.05
    zone_points: str = "original"

    def reset(self, env, rng: np.random.Generator) -> None:
        if self.zone_points not in ("mesh", "original"):
            raise ValueError(f"zone_points must be 'mesh' or 'original', got {self.zone_points!r}")
        n = int(self.n_objects)
        pool = np.asarray(kitting.TRAIN_SHAPES if self.mode == "train" else kitting.TEST_SHAPES)
        if not 1 <= n <= len(pool):
            raise ValueError(f"n_objects must be in 1..{len(pool)}, got {n}")
        shapes = [int(s) for s in rng.choice(pool, n, replace=False)]
        names = split_colors("unseen", self.mode)
        colors = [COLORS[names[k]] for k in rng.permutation(len(names))]

        lo, hi = self.container_xy
        zone_size = (float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi)), float(self.container_height))
        zone_pose = self.random_pose_or_fail(env, zone_size, rng)
        half = tuple(s / 2 for s in zone_size)
        env.add_object(assets.fill_template("container", DIM=zone_size, HALF=half), zone_pose, category="fixed",
                       size=zone_size)

        objs, points = [], {}
        for i in range(n):
            pose = self.random_pose_or_fail(env, OBJECT_SAMPLE_SIZE, rng)
            body = env.add_object(kitting.shape_urdf(shapes[i]), pose, color=colors[i % len(colors)],
                                  size=kitting.shape_size(shapes[i]))
            if self.zone_points == "mesh":
                points[body] = shape_points(shapes[i])
            else:
                points[body] = box_points(kitting.OBJECT_SCALE)
            objs.append((body, 0.0))

        target = objs[0]
        self.add_goal([target], np.ones((1, 1)), [zone_pose], replace=False, rotations=True, metric="zone",
                      params=({target[0]: points[target[0]]}, [(zone_pose, zone_size)]), max_reward=1.0,
                      lang_goal=TEMPLATE.format(obj=kitting.SHAPE_NAMES[shapes[0]]))
