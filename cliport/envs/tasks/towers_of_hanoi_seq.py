"""towers-of-hanoi-seq (F.10): solve 3-disk towers of Hanoi, one named move at a time."""
from __future__ import annotations

import numpy as np

from .. import assets
from ..task import COLORS, Task, apply, split_colors
from . import register

BASE_SIZE = (0.12, 0.36, 0.01)
ROD_POSITIONS = ((0, -0.12, 0.03), (0, 0, 0.03), (0, 0.12, 0.03))
ROD_NAMES = ("lighter brown side", "middle of the stand", "darker brown side")
N_DISKS = 3


def hanoi_moves(n: int, source: int = 0, target: int = 2, spare: int = 1) -> list[tuple[int, int, int]]:
    """(disk, from rod, to rod) moves solving n-disk Hanoi; disk 0 is the smallest."""
    if n == 0:
        return []
    return hanoi_moves(n - 1, source, spare, target) + [(n - 1, source, target)] + hanoi_moves(n - 1, spare, target, source)


@register("towers-of-hanoi-seq-seen-colors", colors="seen")
@register("towers-of-hanoi-seq-unseen-colors", colors="unseen")
@register("towers-of-hanoi-seq-full", colors="full")
class TowersOfHanoiSeq(Task):
    max_steps = 14
    colors = "seen"
    template = "move the {obj} ring to the {loc}"
    completion = "solved towers of hanoi."

    def reset(self, env, rng: np.random.Generator) -> None:
        base_pose = self.random_pose_or_fail(env, BASE_SIZE, rng)
        env.add_object(assets.path("hanoi-stand"), base_pose, "fixed", size=BASE_SIZE)
        names = split_colors(self.colors, self.mode)
        disk_colors = [names[i] for i in rng.choice(len(names), N_DISKS, replace=False)]
        rods = [apply(base_pose, np.array(p, dtype=np.float64)) for p in ROD_POSITIONS]

        disks = []
        for i in range(N_DISKS):
            pos = rods[0] + np.array([0.0, 0.0, 0.015 * (N_DISKS - i - 2)])
            outer, _, thick = assets.HANOI_DISKS[i]
            body = env.add_object(assets.path(f"hanoi-disk{i}"), (pos, base_pose[1]), "rigid",
                                  color=COLORS[disk_colors[i]], size=(2 * outer, 2 * outer, thick))
            disks.append(body)

        moves = hanoi_moves(N_DISKS)
        for disk, _, rod in moves:
            target = (rods[rod], np.array([0.0, 0.0, 0.0, 1.0]))
            self.add_goal(
                [(disks[disk], 0.0)], np.ones((1, 1)), [target], replace=False, rotations=True, metric="pose",
                max_reward=1.0 / len(moves), lang_goal=self.template.format(obj=disk_colors[disk], loc=ROD_NAMES[rod]),
            )
