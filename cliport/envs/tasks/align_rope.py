"""align-rope (F.2): lay a 20-bead rope along one side of a three-sided square, between the
two corners the instruction names.

The rope is a chain of 20 small bodies (collision box, visual sphere) linked by point-to-point
constraints, dropped as a vertical stack at a random place so that it falls into a random
curve. Bead ``i`` should end at ``corner_a + (i + 0.5) * (corner_b - corner_a) / 20``, or at the
mirrored target: either direction of the rope counts. Scoring is the 'pose' metric with a 2 cm
tolerance, 1/20 per bead. The pick-place primitive lifts only 2 cm and moves slowly, so a bead
drags the rope along the table instead of swinging it.
"""
from __future__ import annotations

import math

import numpy as np

from .. import assets
from ..task import COLORS, Task, apply
from . import register

N_PARTS = 20
RADIUS = 0.005
#: side of the square: 2 * radius * n_parts * sqrt(2)
LENGTH = 2 * RADIUS * N_PARTS * math.sqrt(2)
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])

#: (corner a, corner b, direction text); corners are indices into ``square_corners``
DIRECTIONS = (
    (0, 1, "front left tip to front right tip"),
    (0, 2, "front right tip to back right corner"),
    (1, 3, "front left tip to back left corner"),
    (3, 2, "back right corner to back left corner"),
)


def square_corners(length: float = LENGTH) -> np.ndarray:
    """[4, 3] corners of the square in its own frame (z 1 mm): (+,+), (-,+), (+,-), (-,-)."""
    h = length / 2
    return np.array([[h, h, 0.001], [-h, h, 0.001], [h, -h, 0.001], [-h, -h, 0.001]])


def bead_targets(corner_a, corner_b, n: int = N_PARTS) -> np.ndarray:
    """[n, 3] target positions: the centres of n equal segments from corner_a to corner_b."""
    a, b = np.asarray(corner_a, dtype=np.float64), np.asarray(corner_b, dtype=np.float64)
    inc = (b - a) / n
    return a + (np.arange(n)[:, None] + 0.5) * inc


@register("align-rope")
class AlignRope(Task):
    max_steps = 20
    pos_eps = 0.02
    primitive = "pick_place"
    #: 2 cm lift and slow moves (the original's PickPlace(height=0.02, speed=0.001)) with the
    #: core's descent; the oracle solved 2/2 train seeds (0, 1) both so and with an extra 0.1 mm
    #: per step final descent (``descent_step=0.0001``), so that easing is not used
    primitive_options = {"height": 0.02, "speed": 0.001}
    #: the rigid tool: with the original's constraint-held suction head the oracle solved 1/5
    #: train seeds (0-4) of align-rope and of manipulating-rope (a held bead's place descent
    #: reached the floor target without a contact: the head gave way), 5/5 each with the rigid
    #: tool (`bench/bench_sim_tasks.py --tasks align-rope manipulating-rope --episodes 5
    #: --tool-mount constraint|rigid`); the contact hold made no difference
    physics = {"tool_mount": "rigid"}
    template = "align the rope from {direction}"
    completion = "done aligning the rope."
    #: color of the 18 middle beads (the two end beads stay white)
    rope_color = "red"
    #: simulation steps after building the rope, so that it falls and comes to rest
    drop_steps = 480
    #: largest force (N) of each point-to-point link
    link_force = 100.0

    def reset(self, env, rng: np.random.Generator) -> None:
        square_pose = self.random_pose_or_fail(env, (LENGTH, LENGTH, 0.0), rng)
        half = LENGTH / 2 - 0.005
        square = assets.fill_template("square", DIM=(LENGTH, LENGTH), HALF=(half, half))
        env.add_object(square, square_pose, "fixed", size=(LENGTH, LENGTH, 0.0))
        corners = apply(square_pose, square_corners().T).T

        a, b, direction = DIRECTIONS[int(rng.integers(len(DIRECTIONS)))]
        corner_a, corner_b = corners[a], corners[b]
        spacing = float(np.linalg.norm(corner_b - corner_a)) / N_PARTS
        targets = bead_targets(corner_a, corner_b)

        start, _ = self.random_pose_or_fail(env, (0.1, 0.1, 0.1), rng)
        position = np.array(start, dtype=np.float64)
        bead = assets.path("rope-bead")
        client = env.client
        objs, parent = [], None
        for i in range(N_PARTS):
            position[2] += spacing
            color = COLORS[self.rope_color] if 0 < i < N_PARTS - 1 else None
            body = env.add_object(bead, (position.copy(), IDENTITY), "rigid", color=color,
                                  size=(2 * RADIUS, 2 * RADIUS, 2 * RADIUS))
            if parent is not None:
                link = client.createConstraint(
                    parentBodyUniqueId=parent, parentLinkIndex=-1, childBodyUniqueId=body, childLinkIndex=-1,
                    jointType=client.JOINT_POINT2POINT, jointAxis=(0, 0, 0),
                    parentFramePosition=(0, 0, spacing), childFramePosition=(0, 0, 0),
                )
                client.changeConstraint(link, maxForce=self.link_force)
            objs.append((body, 0.0))
            parent = body

        matches = np.clip(np.eye(N_PARTS) + np.eye(N_PARTS)[::-1], 0, 1)
        self.add_goal(
            objs, matches, [(t, IDENTITY) for t in targets], replace=False, rotations=False, metric="pose",
            max_reward=1.0, lang_goal=self.template.format(direction=direction),
        )
        env.step_simulation(self.drop_steps)
