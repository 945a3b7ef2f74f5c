"""stack-block-pyramid (Ravens, demo-conditioned): build a 3-2-1 pyramid of six colored blocks
on a three-colored stand.

The stand, blocks and target positions are stack-block-pyramid-seq's (built by its ``reset``).
The blocks have fixed colors (purple, blue, green, yellow, orange, red) and the goal has three
steps, each letting its blocks fill its targets in any order: the bottom row (purple, blue,
green; 1/2 of the reward), the middle row (yellow, orange; 1/3), the top (red; 1/6). 'pose'
metric with 90 degree block symmetry; 12 actions at most.
"""
from __future__ import annotations

import numpy as np

from ..task import COLORS
from . import register
from .stack_block_pyramid_seq import StackBlockPyramidSeq

BLOCK_COLORS = ("purple", "blue", "green", "yellow", "orange", "red")
#: (first block, last block + 1, reward, row name, blocks phrase) of each goal step
ROWS = (
    (0, 3, 1 / 2, "bottom", "the green, blue and purple blocks"),
    (3, 5, 1 / 3, "middle", "the yellow and orange blocks"),
    (5, 6, 1 / 6, "top", "the red block"),
)


@register("stack-block-pyramid")
class StackBlockPyramid(StackBlockPyramidSeq):
    max_steps = 12
    #: the original's instruction template (one instruction per row)
    instruction = "make the {row} row with {blocks}"
    completion = "done stacking block pyramid."

    def reset(self, env, rng: np.random.Generator) -> None:
        # The parent builds one goal per block (block i to target i); its color draws are
        # replaced by the fixed colors and its six steps regrouped into the three rows.
        super().reset(env, rng)
        if len(self.goals) != 6 or any(len(g.objs) != 1 for g in self.goals):
            raise RuntimeError("stack-block-pyramid: expected six one-block goal steps from stack-block-pyramid-seq")
        blocks = [g.objs[0] for g in self.goals]
        targets = [g.targets[0] for g in self.goals]
        for (body, _), name in zip(blocks, BLOCK_COLORS):
            env.set_color(body, COLORS[name])
        self.goals = []
        for lo, hi, reward, row, phrase in ROWS:
            n = hi - lo
            self.add_goal(
                blocks[lo:hi], np.ones((n, n)), targets[lo:hi], replace=False, rotations=True, metric="pose",
                max_reward=reward, lang_goal=self.instruction.format(row=row, blocks=phrase),
            )
