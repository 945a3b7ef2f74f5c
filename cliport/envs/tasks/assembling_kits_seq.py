"""assembling-kits-seq: put each named shape, in the order the instructions give, into its hole
of a kit board (F.3).

Five shapes, drawn with replacement, are scattered on the table; a kit board with five holes
(thin dark copies of the same shapes, at random yaws) lies at a random pose. Each step's
instruction names the shape's color and its hole, with a spatial word ("top", "bottom", "left",
"right", "middle") when the shape occurs more than once. Reward is 1/5 per shape placed in its
hole in the right order (the 'pose' metric with the shape's rotational symmetry).

Variants (as the paper states): every variant trains on shapes 0-13 and evaluates on shapes 14-19;
``-seen-colors`` uses the training colors in every mode, ``-unseen-colors`` the training colors
in train mode and the evaluation colors otherwise; ``-full`` uses all 20 shapes and all 11 colors
in every mode.
"""
from __future__ import annotations

import math

import numpy as np

from .. import kitting
from ..task import COLORS, Task, apply, split_colors, yaw_pose
from . import register

TEMPLATE = "put the {color} {obj} in the {loc}{obj} hole"
#: footprint used to sample each loose shape's pose (as the original)
OBJECT_SAMPLE_SIZE = (0.08, 0.08, 0.02)


def spatial_words(hole_positions, shapes) -> list[str]:
    """The location word of each hole ("" when its shape is unique), from world positions [n, 2+]:
    "top " if every other hole of the same shape has a larger x with |dx| > |dy|, "bottom " if
    every other has a smaller x with |dx| > |dy|, else "left " / "right " if this hole's y is
    below / above every other's, else "middle "."""
    pos = np.asarray(hole_positions, dtype=np.float64)
    words = []
    for i, shape in enumerate(shapes):
        others = [pos[j] for j, s in enumerate(shapes) if j != i and s == shape]
        if not others:
            words.append("")
            continue
        p = pos[i]
        if all(p[0] < o[0] and abs(p[0] - o[0]) > abs(p[1] - o[1]) for o in others):
            words.append("top ")
        elif all(p[0] > o[0] and abs(p[0] - o[0]) > abs(p[1] - o[1]) for o in others):
            words.append("bottom ")
        elif all(p[1] < o[1] for o in others):
            words.append("left ")
        elif all(p[1] > o[1] for o in others):
            words.append("right ")
        else:
            words.append("middle ")
    return words


@register("assembling-kits-seq-seen-colors", color_split="seen")
@register("assembling-kits-seq-unseen-colors", color_split="unseen")
@register("assembling-kits-seq-full", color_split="full", shape_split="all")
class AssemblingKitsSeq(Task):
    """Sequential kitting with language (the paper's assembling-kits-seq-{seen,unseen}-colors and
    -full). Options: ``color_split`` ("seen", "unseen", "full"), ``shape_split`` ("split": shapes
    0-13 in train mode and 14-19 otherwise; "all": 0-19 always), ``n_objects`` (5)."""

    max_steps = 7
    #: the original's pick-and-place speed (0.01): the primitive leaves a released object at 1 mm
    #: per step for its first 2 cm, so the tip no longer drags it (docs/deviations.md, "Carry
    #: speed"); ``primitive_options={"speed": 0.004}`` gives the slower carry used before
    primitive_options: dict = {}
    completion = "done assembling kit."
    color_split: str = "unseen"
    shape_split: str = "split"
    n_objects: int = 5
    #: every loose shape has the same shape (the original's unused ``homogeneous`` switch)
    homogeneous: bool = False

    def shape_pool(self) -> tuple[int, ...]:
        if self.shape_split == "all":
            return kitting.ALL_SHAPES
        if self.shape_split != "split":
            raise ValueError(f"shape_split must be 'split' or 'all', got {self.shape_split!r}")
        return kitting.TRAIN_SHAPES if self.mode == "train" else kitting.TEST_SHAPES

    def reset(self, env, rng: np.random.Generator) -> None:
        n = int(self.n_objects)
        if not 1 <= n <= len(kitting.KIT_HOLES):
            raise ValueError(f"n_objects must be in 1..{len(kitting.KIT_HOLES)}, got {n}")
        kit_pose = self.random_pose_or_fail(env, kitting.KIT_SIZE, rng)
        env.add_object(kitting.kit_urdf(), kit_pose, category="fixed", size=kitting.KIT_SIZE)

        pool = np.asarray(self.shape_pool())
        if self.homogeneous:
            shapes = [int(rng.choice(pool))] * n
        else:
            shapes = [int(s) for s in rng.choice(pool, n, replace=True)]
        names = split_colors(self.color_split, self.mode)
        color_names = [names[k] for k in rng.permutation(len(names))][:n]

        # holes (fixed dark markers) at random yaws
        targets = []
        for i in range(n):
            pos = apply(kit_pose, np.asarray(kitting.KIT_HOLES[i], dtype=np.float64))
            theta = rng.random() * 2 * math.pi
            target = yaw_pose(pos, theta)
            env.add_object(kitting.shape_urdf(shapes[i], hole=True), target, category="fixed",
                           size=kitting.shape_size(shapes[i], hole=True))
            targets.append(target)
        words = spatial_words([t[0] for t in targets], shapes)

        # loose shapes
        objs = []
        for i in range(n):
            pose = self.random_pose_or_fail(env, OBJECT_SAMPLE_SIZE, rng)
            body = env.add_object(kitting.shape_urdf(shapes[i]), pose, color=COLORS[color_names[i]],
                                  size=kitting.shape_size(shapes[i]))
            objs.append((body, kitting.SHAPE_SYMMETRY[shapes[i]]))

        for i in rng.permutation(n):
            i = int(i)
            obj = kitting.SHAPE_NAMES[shapes[i]]
            self.add_goal([objs[i]], np.ones((1, 1)), [targets[i]], replace=False, rotations=True, metric="pose",
                          max_reward=1.0 / n, lang_goal=TEMPLATE.format(color=color_names[i], obj=obj, loc=words[i]))
        self.max_steps = n

