"""stack-block-pyramid-seq (F.8): build a 3-2-1 pyramid on a three-colored stand, one named
block at a time."""
from __future__ import annotations

import math

import numpy as np

from .. import assets
from ..task import COLORS, Task, multiply, split_colors
from . import register

BASE_SIZE = (0.05, 0.15, 0.005)
BLOCK_SIZE = (0.04, 0.04, 0.04)
#: target positions in the stand frame, bottom row (light, middle, dark), middle row, top
PLACE_POSITIONS = ((0, -0.05, 0.03), (0, 0, 0.03), (0, 0.05, 0.03), (0, -0.025, 0.08), (0, 0.025, 0.08), (0, 0, 0.13))


@register("stack-block-pyramid-seq-seen-colors", colors="seen")
@register("stack-block-pyramid-seq-unseen-colors", colors="unseen")
@register("stack-block-pyramid-seq-full", colors="full")
class StackBlockPyramidSeq(Task):
    max_steps = 12
    colors = "seen"
    template = "put the {pick} block on {place}"
    completion = "done stacking block pyramid."

    def reset(self, env, rng: np.random.Generator) -> None:
        base_pose = self.random_pose_or_fail(env, BASE_SIZE, rng)
        env.add_object(assets.path("stacking-stand"), base_pose, "fixed", size=BASE_SIZE)
        names = split_colors(self.colors, self.mode)
        names = [names[i] for i in rng.permutation(len(names))]  # a shuffled copy

        blocks = []
        for i in range(6):
            pose = self.random_pose_or_fail(env, BLOCK_SIZE, rng)
            body = env.add_object(assets.path("block"), pose, "rigid", color=COLORS[names[i]], size=BLOCK_SIZE)
            blocks.append((body, math.pi / 2))

        targets = [(multiply(base_pose, (np.array(p, dtype=np.float64), np.array([0.0, 0.0, 0.0, 1.0])))[0], base_pose[1])
                   for p in PLACE_POSITIONS]
        c = names
        places = (
            "the lightest brown block",
            "the middle brown block",
            "the darkest brown block",
            f"the {c[0]} and {c[1]} blocks",
            f"the {c[1]} and {c[2]} blocks",
            f"the {c[3]} and {c[4]} blocks",
        )
        for i in range(6):
            self.add_goal(
                [blocks[i]], np.ones((1, 1)), [targets[i]], replace=False, rotations=True, metric="pose",
                max_reward=1.0 / 6, lang_goal=self.template.format(pick=c[i], place=places[i]),
            )
