"""assembling-kits (Ravens, demo-conditioned): put five shapes into the holes of a kit board.

Five shapes are drawn with replacement (shapes 0-13 in train mode, 14-19 in val and test mode,
as the original), their thin dark hole markers sit at the kit's five hole positions at random
yaws, and the loose shapes lie at random free poses with the fixed colors purple, blue, green,
yellow and red. One goal step: every shape may fill any hole of the same shape ('pose' metric
with the shape's rotational symmetry, 1/5 of the reward per shape placed); 10 actions at most.
The kit, shapes and primitive settings are assembling-kits-seq's.
"""
from __future__ import annotations

import math

import numpy as np

from .. import kitting
from ..task import COLORS, apply, yaw_pose
from . import register
from .assembling_kits_seq import OBJECT_SAMPLE_SIZE, AssemblingKitsSeq

OBJECT_COLORS = ("purple", "blue", "green", "yellow", "red")


@register("assembling-kits")
class AssemblingKits(AssemblingKitsSeq):
    max_steps = 10
    #: the original's instruction (one for the whole task)
    instruction = "put all the blocks inside the holes they fit in"
    completion = "done assembling blocks."
    shape_split = "split"
    n_objects = 5

    def reset(self, env, rng: np.random.Generator) -> None:
        n = int(self.n_objects)
        if not 1 <= n <= len(OBJECT_COLORS):
            raise ValueError(f"n_objects must be in 1..{len(OBJECT_COLORS)}, got {n}")
        kit_pose = self.random_pose_or_fail(env, kitting.KIT_SIZE, rng)
        env.add_object(kitting.kit_urdf(), kit_pose, category="fixed", size=kitting.KIT_SIZE)

        pool = np.asarray(self.shape_pool())
        # as the original, the homogeneous switch applies outside train mode only
        if self.homogeneous and self.mode != "train":
            shapes = [int(rng.choice(pool))] * n
        else:
            shapes = [int(s) for s in rng.choice(pool, n, replace=True)]
        #: shape index of each loose shape (and of its hole), for inspection
        self.shapes = shapes

        targets = []
        for i in range(n):
            pos = apply(kit_pose, np.asarray(kitting.KIT_HOLES[i], dtype=np.float64))
            target = yaw_pose(pos, rng.random() * 2 * math.pi)
            env.add_object(kitting.shape_urdf(shapes[i], hole=True), target, category="fixed",
                           size=kitting.shape_size(shapes[i], hole=True))
            targets.append(target)

        objs = []
        for i in range(n):
            pose = self.random_pose_or_fail(env, OBJECT_SAMPLE_SIZE, rng)
            body = env.add_object(kitting.shape_urdf(shapes[i]), pose, color=COLORS[OBJECT_COLORS[i]],
                                  size=kitting.shape_size(shapes[i]))
            objs.append((body, kitting.SHAPE_SYMMETRY[shapes[i]]))
        shape_arr = np.asarray(shapes)
        matches = (shape_arr[:, None] == shape_arr[None, :]).astype(np.int64)
        self.add_goal(objs, matches, targets, replace=False, rotations=True, metric="pose",
                      max_reward=1.0, lang_goal=self.instruction)
