"""align-box-corner (Ravens, demo-conditioned): place a brown box of random size so that a corner
of it fills a green L-shaped corner marker.

The box's extents are uniform in [0.05, 0.15] x [0.05, 0.15] x [0.01, 0.06] m. The marker sits
at a random pose (footprint = the box's) with its L just outside the +x +y corner of a box
centred on it. Four poses put a box corner into the marker: the marker's pose, the same turned
by pi, and the two quarter turns about the marker's corner (the box's centre offset by
(sx/2 - sy/2, sy/2 - sx/2) in the marker frame). Goal: any of the four within 1 cm and 15
degrees; three actions are allowed. The box gets a random brown shade (0.5-1.5 x brown).
"""
from __future__ import annotations

import math

import numpy as np

from .. import assets, assets_ravens
from ..task import Task, multiply, yaw_pose
from ...geometry import yaw_from_quat
from . import register

BROWN_255 = (156, 117, 95)
SIZE_RANGE = ((0.05, 0.15), (0.05, 0.15), (0.01, 0.06))


def random_brown(rng: np.random.Generator) -> tuple[float, float, float]:
    """The original's ``color_random_brown``: brown times a shade uniform in [0.5, 1.5)."""
    shade = rng.random() + 0.5
    return tuple(min(1.0, shade * c / 255.0) for c in BROWN_255)


def corner_targets(corner_pose, box_size) -> list:
    """The four box poses that fill the corner marker at ``corner_pose`` (see the module)."""
    theta = yaw_from_quat(corner_pose[1])
    flipped = yaw_pose(corner_pose[0], theta + math.pi)
    offset = (box_size[0] / 2 - box_size[1] / 2, box_size[1] / 2 - box_size[0] / 2, 0.0)
    quarter = multiply(corner_pose, yaw_pose(offset, math.pi / 2))
    three_quarters = multiply(corner_pose, yaw_pose(offset, 3 * math.pi / 2))
    return [corner_pose, flipped, quarter, three_quarters]


@register("align-box-corner")
class AlignBoxCorner(Task):
    max_steps = 3
    template = "align the brown box with the green corner"
    completion = "done with alignment"

    def reset(self, env, rng: np.random.Generator) -> None:
        box_size = tuple(float(lo + rng.random() * (hi - lo)) for lo, hi in SIZE_RANGE)
        self.box_size = box_size

        corner_size = (box_size[0], box_size[1], 0.0)
        corner_pose = self.random_pose_or_fail(env, corner_size, rng)
        env.add_object(assets_ravens.corner(box_size[0], box_size[1]), corner_pose, "fixed", size=corner_size)
        self.corner_pose = corner_pose
        targets = corner_targets(corner_pose, box_size)

        box_pose = self.random_pose_or_fail(env, box_size, rng)
        box = env.add_object(assets.fill_template("box", DIM=box_size), box_pose, "rigid",
                             color=random_brown(rng), size=box_size)
        self.add_goal(
            [(box, 2 * math.pi)], np.ones((1, 4)), targets, replace=False, rotations=True, metric="pose",
            max_reward=1.0, lang_goal=self.template,
        )
