"""manipulating-rope (Ravens, demo-conditioned): lay a 20-bead rope along the open side of a
three-sided square, completing the square.

The square and the rope are align-rope's (built by its ``reset``: the same 20-bead chain, the
same drop, the 2 cm lift and slow pick-place, ``pos_eps`` 0.02). The goal is always the open
side, from corner (+h, +h) to corner (-h, +h) of the square's frame, bead ``i`` at the centre of
the ``i``-th of 20 equal segments, or the mirrored order: 'pose' metric without rotations, 1/20
of the reward per bead; 20 actions at most.
"""
from __future__ import annotations

import numpy as np

from ..task import apply
from . import register
from .align_rope import IDENTITY, N_PARTS, AlignRope, bead_targets, square_corners

#: corners (indices into ``square_corners``) bounding the square's open side
OPEN_SIDE = (0, 1)


@register("manipulating-rope")
class ManipulatingRope(AlignRope):
    max_steps = 20
    pos_eps = 0.02
    #: the original's instruction (one for the whole task)
    instruction = "manipulate the rope to complete the square"
    completion = "done manipulating the rope."

    def reset(self, env, rng: np.random.Generator) -> None:
        # The parent draws one of four sides for its instruction; the goal is replaced by the
        # open side here (the rope, the square and the drop do not depend on that draw).
        super().reset(env, rng)
        if len(self.goals) != 1 or len(self.goals[0].objs) != N_PARTS or len(env.obj_ids["fixed"]) != 1:
            raise RuntimeError("manipulating-rope: expected align-rope's square and one 20-bead goal step")
        goal = self.goals[0]
        square_pose = env.pose(env.obj_ids["fixed"][0])
        corners = apply(square_pose, square_corners().T).T
        targets = bead_targets(corners[OPEN_SIDE[0]], corners[OPEN_SIDE[1]])
        self.goals = []
        self.add_goal(
            goal.objs, goal.matches, [(t, IDENTITY.copy()) for t in targets], replace=False, rotations=False,
            metric="pose", max_reward=1.0, lang_goal=self.instruction,
        )
