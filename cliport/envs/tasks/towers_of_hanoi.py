"""towers-of-hanoi (Ravens, demo-conditioned): solve 3-disk towers of Hanoi on a three-rod stand.

The scene is towers-of-hanoi-seq's (the same stand, rods and disks, built by its ``reset``); the
disks keep the Ravens disk colors (disk 0, the smallest, red; disk 1 yellow; disk 2 green) and
every one of the seven goal steps carries the single instruction "solve towers of hanoi". The
steps are the optimal move sequence, 1/7 of the reward each, 'pose' metric with the rotation
ignored; 14 actions at most.
"""
from __future__ import annotations

import numpy as np

from ..task import COLORS
from . import register
from .towers_of_hanoi_seq import N_DISKS, TowersOfHanoiSeq

#: color of disks 0 (smallest), 1 and 2, as the Ravens disk URDFs
DISK_COLORS = ("red", "yellow", "green")


@register("towers-of-hanoi")
class TowersOfHanoi(TowersOfHanoiSeq):
    max_steps = 14
    #: the original's instruction (one for the whole task)
    instruction = "solve towers of hanoi"
    completion = "solved towers of hanoi."

    def reset(self, env, rng: np.random.Generator) -> None:
        # The parent's reset also draws ring colors for its instructions; they are replaced here.
        super().reset(env, rng)
        disks = []
        for goal in self.goals:
            body = goal.objs[0][0]
            if body not in disks:
                disks.append(body)
        disks.sort(key=env.obj_ids["rigid"].index)
        if len(disks) != N_DISKS:
            raise RuntimeError(f"towers-of-hanoi: expected {N_DISKS} disks in the goals, found {len(disks)}")
        for body, name in zip(disks, DISK_COLORS):
            env.set_color(body, COLORS[name])
        for goal in self.goals:
            goal.lang_goal = self.instruction
