"""separating-piles (F.9): push a pile of 50 small blocks into the square zone of the named
color with a spatula; a second zone of another color is the distractor.

Scoring is the 'zone' metric over the blocks against the target zone (one sample point per
block), so the score is the fraction of blocks inside it. The oracle is the greedy expert of
the task base with ``replace=True``: each push starts at the block farthest from the zone
centre and heads for the centre (the push primitive stops 5 cm short of it).
"""
from __future__ import annotations

import math

import numpy as np

from .. import assets
from ..task import COLORS, SceneError, Task, box_points, yaw_pose, split_colors
from . import register

ZONE_SIZE = (0.15, 0.15, 0.0)
BLOCK_SIZE = (0.01, 0.01, 0.01)
#: the pile's blocks are spread uniformly over this square (x, y of its low corner, side)
PILE_CORNER = (0.40, -0.10)
PILE_SIDE = 0.2
PILE_Z = 0.01


@register("separating-piles-seen-colors", colors="seen")
@register("separating-piles-unseen-colors", colors="unseen")
@register("separating-piles-full", colors="full")
class SeparatingPiles(Task):
    max_steps = 20
    ee = "spatula"
    primitive = "push"
    colors = "seen"
    num_blocks = 50
    template = "push the pile of {block_color} blocks into the {square_color} square"
    completion = "done separating pile."
    #: the two zones' centres are at least this far apart
    min_zone_distance = 0.2
    #: draws of the second zone's pose before the scene is rebuilt (the original looped forever)
    zone_attempts = 100

    def reset(self, env, rng: np.random.Generator) -> None:
        names = split_colors(self.colors, self.mode)
        zone1_color, zone2_color, block_color = (names[i] for i in rng.choice(len(names), 3, replace=False))

        zone1_pose = self.random_pose_or_fail(env, ZONE_SIZE, rng)
        for _ in range(self.zone_attempts):
            zone2_pose = self.random_pose_or_fail(env, ZONE_SIZE, rng)
            if np.linalg.norm(zone2_pose[0] - zone1_pose[0]) >= self.min_zone_distance:
                break
        else:
            raise SceneError(
                f"separating-piles: no second zone {self.min_zone_distance} m from the first in {self.zone_attempts} draws"
            )
        zone = assets.path("zone")
        env.add_object(zone, zone1_pose, "fixed", color=COLORS[zone1_color], size=ZONE_SIZE)
        env.add_object(zone, zone2_pose, "fixed", color=COLORS[zone2_color], size=ZONE_SIZE)
        target = int(rng.integers(2))
        target_pose = (zone1_pose, zone2_pose)[target]
        target_color = (zone1_color, zone2_color)[target]

        block = assets.path("small-block")
        points = box_points(BLOCK_SIZE)  # a single point per block
        objs, object_points = [], {}
        for _ in range(self.num_blocks):
            x = PILE_CORNER[0] + rng.random() * PILE_SIDE
            y = PILE_CORNER[1] + rng.random() * PILE_SIDE
            yaw = rng.random() * 2 * math.pi
            body = env.add_object(block, yaw_pose((x, y, PILE_Z), yaw), "rigid", color=COLORS[block_color], size=BLOCK_SIZE)
            objs.append((body, 0.0))
            object_points[body] = points

        self.add_goal(
            objs, np.ones((self.num_blocks, 1)), [target_pose], replace=True, rotations=False, metric="zone",
            params=(object_points, [(target_pose, ZONE_SIZE)]), max_reward=1.0,
            lang_goal=self.template.format(block_color=block_color, square_color=target_color),
        )
