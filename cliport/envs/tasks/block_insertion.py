"""block-insertion (Ravens, demo-conditioned): put the red L-shaped block into the L-shaped hole
of a gray fixture.

Both are placed at random free poses (footprint 0.1 x 0.1, random yaw); the goal is the
fixture's pose, with no rotational symmetry (2 pi: the L fits one way only), within the default
1 cm and 15 degrees. Three actions are allowed. There is no instruction to follow; the original's
template is kept as the info's language goal.
"""
from __future__ import annotations

import math

import numpy as np

from .. import assets, assets_ravens  # noqa: F401  (assets_ravens registers the ell and fixture)
from ..task import Task
from . import register

#: footprint (and height) used to sample the block's and the fixture's poses
SIZE = (0.1, 0.1, 0.04)


@register("block-insertion")
class BlockInsertion(Task):
    max_steps = 3
    template = "put the L shape block in the L shape hole"
    completion = "done with insertion."

    def reset(self, env, rng: np.random.Generator) -> None:
        block_pose = self.random_pose_or_fail(env, SIZE, rng)
        block = env.add_object(assets.path("ell"), block_pose, "rigid", size=SIZE)
        fixture_pose = self.random_pose_or_fail(env, SIZE, rng)
        env.add_object(assets.path("fixture"), fixture_pose, "fixed", size=SIZE)
        self.add_goal(
            [(block, 2 * math.pi)], np.ones((1, 1)), [fixture_pose], replace=False, rotations=True,
            metric="pose", max_reward=1.0, lang_goal=self.template,
        )
