"""packing-boxes (Ravens, demo-conditioned): pack every box into a brown container.

The container (x and y uniform in [0.05, 0.3] m, 0.05 m tall) is split into boxes with
packing-boxes-pairs' random KD-tree, so the boxes fill it exactly; each box gets a random color
(any color but brown, with replacement) and starts at a random free pose. One goal step, the
'zone' metric over all boxes with a 0.08 m height bound (the original's); 20 actions at most.
Each box's oracle target is its slot resting on the container's bottom plate (see
packing-boxes-pairs, ``rest_targets_on_bottom``).
"""
from __future__ import annotations

import numpy as np

from .. import assets
from ..task import COLORS, SceneError, box_points, multiply
from . import register
from .packing_boxes_pairs import CONTAINER_XY, CONTAINER_Z, IDENTITY, PLATE, PackingBoxesPairs, split_volume

#: box colors: every color but the container's brown
BOX_COLORS = tuple(c for c in COLORS if c != "brown")


@register("packing-boxes")
class PackingBoxes(PackingBoxesPairs):
    max_steps = 20
    #: the original's instruction (one for the whole task)
    instruction = "pack all the boxes inside the brown box"
    completion = "done packing boxes."
    zone_z_max = 0.08

    def reset(self, env, rng: np.random.Generator) -> None:
        lo, hi = CONTAINER_XY
        zone_size = (lo + rng.random() * (hi - lo), lo + rng.random() * (hi - lo), CONTAINER_Z)
        zone_pose = self.random_pose_or_fail(env, zone_size, rng)
        half = np.asarray(zone_size) / 2
        container = assets.fill_template("container", DIM=zone_size, HALF=half)
        env.add_object(container, zone_pose, "fixed", size=zone_size)

        leaves = split_volume(zone_size, rng, margin=self.margin, min_dim=self.min_object_dim)
        objs, targets, points = [], [], {}
        for leaf in leaves:
            size = leaf[3:] - leaf[:3]
            slot = leaf[:3] + size / 2 - np.array([half[0], half[1], 0.0])
            if self.rest_targets_on_bottom:
                slot[2] = -half[2] + PLATE / 2 + size[2] / 2
            target = multiply(zone_pose, (slot, IDENTITY))
            color = BOX_COLORS[int(rng.integers(len(BOX_COLORS)))]
            pose = self.get_random_pose(env, size, rng)
            if pose[0] is None:
                raise SceneError(f"packing-boxes: no free space for a box of size {tuple(np.round(size, 3))}")
            body = env.add_object(assets.fill_template("box", DIM=size), pose, "rigid", color=COLORS[color], size=size)
            objs.append((body, 0.0))
            targets.append((np.asarray(target[0]), np.asarray(target[1])))
            points[body] = box_points(size)

        self.add_goal(
            objs, np.eye(len(objs)), targets, replace=False, rotations=True, metric="zone",
            params=(points, [(zone_pose, zone_size)]), max_reward=1.0, lang_goal=self.instruction,
        )
