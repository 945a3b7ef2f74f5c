"""sweeping-piles (Ravens, demo-conditioned): push a pile of 50 small blocks into a green square
with a spatula.

One green zone outline (the 0.12 m ``zone`` asset) at a random free pose; 50 blocks of 1 cm at
x = 0.40 + U * 0.2, y = -0.10 + U * 0.2, random yaw (the same pile as separating-piles), red as
the original's small block. Scoring: the 'zone' metric over the blocks (one point each) against the
0.12 x 0.12 zone, so the score is the fraction of blocks inside; 20 pushes are allowed. The
expert is separating-piles' (push from the farthest block still outside the zone to the zone
centre; ``oracle_outside_only=False`` gives the generic expert, as the original).
"""
from __future__ import annotations

import math

import numpy as np

from .. import assets
from ..task import COLORS, box_points, yaw_pose
from . import register
from .separating_piles import BLOCK_SIZE, PILE_CORNER, PILE_SIDE, PILE_Z, SeparatingPiles

ZONE_SIZE = (0.12, 0.12, 0.0)


@register("sweeping-piles")
class SweepingPiles(SeparatingPiles):
    max_steps = 20
    template = "push the pile of blocks into the green square"
    completion = "done sweeping."

    def reset(self, env, rng: np.random.Generator) -> None:
        zone_pose = self.random_pose_or_fail(env, ZONE_SIZE, rng)
        env.add_object(assets.path("zone"), zone_pose, "fixed", size=ZONE_SIZE)

        block = assets.path("small-block")
        points = box_points(BLOCK_SIZE)  # a single point per block
        objs, object_points = [], {}
        for _ in range(self.num_blocks):
            x = PILE_CORNER[0] + rng.random() * PILE_SIDE
            y = PILE_CORNER[1] + rng.random() * PILE_SIDE
            yaw = rng.random() * 2 * math.pi
            body = env.add_object(block, yaw_pose((x, y, PILE_Z), yaw), "rigid", color=COLORS["red"], size=BLOCK_SIZE)
            objs.append((body, 0.0))
            object_points[body] = points

        self.add_goal(
            objs, np.ones((self.num_blocks, 1)), [zone_pose], replace=True, rotations=False, metric="zone",
            params=(object_points, [(zone_pose, ZONE_SIZE)]), max_reward=1.0, lang_goal=self.template,
        )
