"""put-block-in-bowl (F.5): put the blocks of one color into bowls of another color."""
from __future__ import annotations

import numpy as np

from .. import assets
from ..task import COLORS, Task, split_colors
from . import register

BLOCK_SIZE = (0.04, 0.04, 0.04)
BOWL_SIZE = (0.12, 0.12, 0.0)  # footprint used for pose sampling
N_DISTRACTORS = 6


@register("put-block-in-bowl-seen-colors", colors="seen")
@register("put-block-in-bowl-unseen-colors", colors="unseen")
@register("put-block-in-bowl-full", colors="full")
class PutBlockInBowl(Task):
    max_steps = 10
    pos_eps = 0.05
    colors = "seen"
    template = "put the {pick} blocks in a {place} bowl"
    completion = "done placing blocks in bowls."
    #: attempts at placing the distractors before giving up on the ones that do not fit
    distractor_attempts = 30

    def reset(self, env, rng: np.random.Generator) -> None:
        n_bowls = int(rng.integers(1, 4))
        n_blocks = int(rng.integers(1, n_bowls + 1))
        names = split_colors(self.colors, self.mode)
        block_color, bowl_color = (names[i] for i in rng.choice(len(names), 2, replace=False))
        bowl_size = (2 * assets.BOWL_RADIUS, 2 * assets.BOWL_RADIUS, assets.BOWL_HEIGHT)

        bowl_poses = []
        for _ in range(n_bowls):
            pose = self.random_pose_or_fail(env, BOWL_SIZE, rng)
            env.add_object(assets.path("bowl"), pose, "fixed", color=COLORS[bowl_color], size=bowl_size)
            bowl_poses.append(pose)
        blocks = []
        for _ in range(n_blocks):
            pose = self.random_pose_or_fail(env, BLOCK_SIZE, rng)
            body = env.add_object(assets.path("block"), pose, "rigid", color=COLORS[block_color], size=BLOCK_SIZE)
            blocks.append((body, 0.0))
        self.add_goal(
            blocks, np.ones((n_blocks, n_bowls)), bowl_poses, replace=False, rotations=True, metric="pose",
            max_reward=1.0, lang_goal=self.template.format(pick=block_color, place=bowl_color),
        )
        self.max_steps = n_blocks + 1  # one mistake allowed

        # Distractors: blocks or bowls (rigid) in the colors not used above, in COLORS order.
        others = [c for c in COLORS if c not in (block_color, bowl_color)]
        placed = 0
        for _ in range(self.distractor_attempts):
            if placed == N_DISTRACTORS:
                break
            is_block = rng.random() > 0.5
            size = BLOCK_SIZE if is_block else BOWL_SIZE
            pose = self.get_random_pose(env, size, rng)
            if pose[0] is None:
                continue
            color = COLORS[others[placed % len(others)]]
            if is_block:
                env.add_object(assets.path("block"), pose, "rigid", color=color, size=BLOCK_SIZE)
            else:
                env.add_object(assets.path("bowl"), pose, "rigid", color=color, size=bowl_size)
            placed += 1
