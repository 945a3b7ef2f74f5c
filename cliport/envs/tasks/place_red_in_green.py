"""place-red-in-green (Ravens, demo-conditioned): put every red block into a green bowl.

1-3 fixed green bowls and 1..n_bowls red blocks, then six distractors, each a block or a bowl
(rigid) with equal chance: blocks in the colors other than red, bowls in the colors other than
green, taken in ``COLORS`` order (the n-th distractor gets the n-th color of its kind's list).
Goal: each red block in any green bowl (5 cm, rotation ignored); ten actions are allowed. The
colors never change, in any mode; there is no instruction to follow (the original's template
is kept as the info's language goal).
"""
from __future__ import annotations

import numpy as np

from .. import assets
from ..task import COLORS, Task
from . import register
from .put_block_in_bowl import BLOCK_SIZE, BOWL_SIZE

N_DISTRACTORS = 6


@register("place-red-in-green")
class PlaceRedInGreen(Task):
    max_steps = 10
    pos_eps = 0.05
    template = "put the red blocks in a green bowl"
    completion = "done placing blocks in bowls."
    #: attempts at placing the distractors before giving up on the ones that do not fit (the
    #: original looped until all six were placed)
    distractor_attempts = 30

    def reset(self, env, rng: np.random.Generator) -> None:
        n_bowls = int(rng.integers(1, 4))
        n_blocks = int(rng.integers(1, n_bowls + 1))
        bowl_extent = (2 * assets.BOWL_RADIUS, 2 * assets.BOWL_RADIUS, assets.BOWL_HEIGHT)

        bowl_poses = []
        for _ in range(n_bowls):
            pose = self.random_pose_or_fail(env, BOWL_SIZE, rng)
            env.add_object(assets.path("bowl"), pose, "fixed", color=COLORS["green"], size=bowl_extent)
            bowl_poses.append(pose)
        blocks = []
        for _ in range(n_blocks):
            pose = self.random_pose_or_fail(env, BLOCK_SIZE, rng)
            body = env.add_object(assets.path("block"), pose, "rigid", color=COLORS["red"], size=BLOCK_SIZE)
            blocks.append((body, 0.0))
        self.add_goal(
            blocks, np.ones((n_blocks, n_bowls)), bowl_poses, replace=False, rotations=True, metric="pose",
            max_reward=1.0, lang_goal=self.template,
        )

        bowl_colors = [c for c in COLORS if c != "green"]
        block_colors = [c for c in COLORS if c != "red"]
        placed = 0
        for _ in range(self.distractor_attempts):
            if placed == N_DISTRACTORS:
                break
            is_block = rng.random() > 0.5
            size = BLOCK_SIZE if is_block else BOWL_SIZE
            pose = self.get_random_pose(env, size, rng)
            if pose[0] is None:
                continue
            colors = block_colors if is_block else bowl_colors
            color = COLORS[colors[placed % len(colors)]]
            if is_block:
                env.add_object(assets.path("block"), pose, "rigid", color=color, size=BLOCK_SIZE)
            else:
                env.add_object(assets.path("bowl"), pose, "rigid", color=color, size=bowl_extent)
            placed += 1
