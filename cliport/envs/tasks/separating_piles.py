"""separating-piles (F.9): push a pile of 50 small blocks into the square zone of the named
color with a spatula; a second zone of another color is the distractor.

Scoring is the 'zone' metric over the blocks against the target zone (one sample point per
block), so the score is the fraction of blocks inside it. The oracle pushes the block farthest
from the zone centre, among those not yet inside the zone, toward the centre (the push
primitive stops 5 cm short of it).
"""
from __future__ import annotations

import math

import numpy as np

from .. import assets
from ...geometry import pix_to_xyz
from ..task import COLORS, SceneError, Task, apply, box_points, invert, split_colors, yaw_pose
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
    #: ``True``: the oracle pushes the farthest block among those still outside the zone;
    #: ``False``: the task base's oracle, as the original, which pushes the farthest block even
    #: when it is already inside (so a few blocks just past an edge can be left there for good)
    oracle_outside_only = True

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

    def blocks_outside(self, env, goal) -> list[int]:
        """Indices (into ``goal.objs``) of the blocks whose sample point is outside the zone."""
        object_points, zones = goal.params
        (zone_pose, zone_size), = zones
        to_zone = invert(zone_pose)
        out = []
        for i, (body, _) in enumerate(goal.objs):
            local = apply(to_zone, apply(env.pose(body), object_points[body]))
            inside = (np.abs(local[0]) < zone_size[0] / 2) & (np.abs(local[1]) < zone_size[1] / 2) \
                & (local[2] < self.zone_bounds[2, 1])
            if not inside.all():
                out.append(i)
        return out

    def oracle(self, env, rng: np.random.Generator):
        """Push from a pixel of the visible block farthest from the zone centre (among the blocks
        outside the zone) to the centre; ``None`` (and the goals cleared, as the task base does)
        when every block left outside is hidden or out of view."""
        if not self.oracle_outside_only or not self.goals:
            return super().oracle(env, rng)
        goal = self.goals[0]
        zone_pose = goal.targets[0]
        centre = np.asarray(zone_pose[0], dtype=np.float64)
        outside = self.blocks_outside(env, goal)
        if not outside:
            return super().oracle(env, rng)
        dists = [float(np.linalg.norm(env.pose(goal.objs[i][0])[0][:2] - centre[:2])) for i in outside]
        _, hmap, mask = env.get_true_image()
        for k in np.argsort(dists, kind="stable")[::-1]:
            cells = np.flatnonzero(mask == goal.objs[outside[int(k)]][0])
            if cells.size:
                break
        else:
            self.goals = []
            return None
        pix = np.unravel_index(int(cells[rng.integers(cells.size)]), mask.shape)
        identity = np.array([0.0, 0.0, 0.0, 1.0])
        pick = np.asarray(pix_to_xyz(pix, hmap, self.bounds, self.pix_size), dtype=np.float64)
        return (pick, identity), (centre.copy(), identity)
