"""palletizing-boxes (Ravens, demo-conditioned): stack 18 boxes on a pallet, one at a time.

The pallet (0.3 x 0.25 m) is fixed at (0.5, 0.25, 0.02). A 0.19 m cube of 2 x 3 x 3 boxes with
1 cm gaps is built on it, each layer turned by a quarter relative to the one below (boxes
0.09 x 0.0567 x 0.0567 m, random brown shades). The scene is then "depalletized" in random
order: repeatedly a random cell among the top 3 cm of the stack's top-down view picks a box, whose
pose is stored as its target and which is parked off the table; the reversed order is the order
the boxes come back in. Whenever no box is left in the half y in [-0.5, 0] of the workspace, the
next one appears at (0.5, -0.25, 0.1) with a random yaw, followed by 480 settling steps (also
after every action). If boxes remain to be stacked when none is left to hand out, the goal is
dropped and the episode ends (the original's "toppled" rule).

Goal: the 'zone' metric over the boxes' 2 cm point grids against the pallet's 0.3 x 0.25 x 0.25
zone (partial credit), each box matched to its own stack slot for the oracle; 30 actions.
"""
from __future__ import annotations

import math

import numpy as np

from .. import assets, assets_ravens
from ...geometry import IMAGE_SHAPE, PIXEL_SIZE, TASK_BOUNDS
from ..task import Task, apply, box_points, invert, multiply, yaw_pose
from . import register
from .align_box_corner import random_brown

ZONE_SIZE = (0.3, 0.25, 0.25)
ZONE_POSITION = (0.5, 0.25, 0.02)
STACK_SIZE = (0.19, 0.19, 0.19)
STACK_DIM = (2, 3, 3)
MARGIN = 0.01
SPAWN_POSITION = (0.5, -0.25, 0.1)
#: parked boxes rest on the floor in a row at y = -3 m, 0.25 m apart from x = -2 m, far outside
#: every view (the original moved each 10 m along -y, where its 200 m floor caught them in a heap;
#: the floor here is 10 m wide, and boxes in a heap cost 7 times more physics time per step)
PARK_Y, PARK_X0, PARK_DX = -3.0, -2.0, 0.25
SPAWN_SETTLE_STEPS = 480


def stack_layout():
    """[(box size, position in the pallet frame)] of the 18 boxes, layer by layer (each layer
    transposed relative to the one below, as the original)."""
    dim = list(STACK_DIM)
    size = [(STACK_SIZE[k] - (dim[k] - 1) * MARGIN) / dim[k] for k in range(3)]
    out = []
    for z in range(dim[2]):
        dim[0], dim[1] = dim[1], dim[0]
        size[0], size[1] = size[1], size[0]
        for y in range(dim[1]):
            for x in range(dim[0]):
                pos = (
                    (x + 0.5) * size[0] + x * MARGIN - STACK_SIZE[0] / 2,
                    (y + 0.5) * size[1] + y * MARGIN - STACK_SIZE[1] / 2,
                    (z + 0.5) * size[2] + z * MARGIN + 0.03,
                )
                out.append((tuple(size), pos))
    return out


def top_view(env, bodies, sizes):
    """Top-down view of the boxes ``bodies`` from their poses and sizes: ``(height, owner)`` over
    the heightmap cells (cell centres), the top face height of the highest box over each cell
    and its body id (0 where none). The original read the oracle camera's heightmap and mask;
    computing it from the geometry gives the same cells under every renderer."""
    rows, cols = IMAGE_SHAPE
    u, v = np.mgrid[0:rows, 0:cols]
    world = np.stack([
        TASK_BOUNDS[0, 0] + (v.ravel() + 0.5) * PIXEL_SIZE,
        TASK_BOUNDS[1, 0] + (u.ravel() + 0.5) * PIXEL_SIZE,
        np.zeros(u.size),
    ])
    height = np.zeros(u.size)
    owner = np.zeros(u.size, dtype=np.int64)
    for body in bodies:
        pose = env.pose(body)
        size = sizes[body]
        local = apply(invert(pose), world)
        under = (np.abs(local[0]) <= size[0] / 2) & (np.abs(local[1]) <= size[1] / 2)
        top = pose[0][2] + size[2] / 2
        higher = under & (top > height)
        height[higher] = top
        owner[higher] = body
    return height.reshape(rows, cols), owner.reshape(rows, cols)


@register("palletizing-boxes")
class PalletizingBoxes(Task):
    max_steps = 30
    template = "stack all the boxes on the pallet"
    completion = "done stacking boxes."

    def reset(self, env, rng: np.random.Generator) -> None:
        zone_pose = yaw_pose(ZONE_POSITION, 0.0)
        self.zone_pose = zone_pose
        self.pallet = env.add_object(assets.path("pallet"), zone_pose, "fixed", size=assets_ravens.PALLET_SIZE)

        objs, object_points = [], {}
        for size, pos in stack_layout():
            pose = multiply(zone_pose, (np.asarray(pos), np.array([0.0, 0.0, 0.0, 1.0])))
            body = env.add_object(assets.fill_template("box", DIM=size), pose, "rigid", color=random_brown(rng), size=size)
            objs.append((body, 0.0))
            object_points[body] = box_points(size)

        # Depalletize at random from the top to get the targets and the order of the boxes.
        targets: dict[int, tuple] = {}
        order: list[int] = []
        left = [b for b, _ in objs]
        sizes = dict(zip(left, (size for size, _ in stack_layout())))
        while left:
            height, owner = top_view(env, left, sizes)
            top = np.argwhere(height > np.max(height) - 0.03)
            u, v = top[int(math.floor(rng.random() * len(top)))]
            body = int(owner[u, v])
            pos, rot = env.pose(body)
            park = (PARK_X0 + PARK_DX * len(order), PARK_Y, sizes[body][2] / 2)
            self._move(env, body, (np.asarray(park), rot))
            order.append(body)
            targets[body] = (pos, rot)
            left.remove(body)
        order.reverse()
        self.to_spawn = order

        self.add_goal(
            objs, np.eye(len(objs)), [targets[b] for b, _ in objs], replace=False, rotations=True, metric="zone",
            params=(object_points, [(zone_pose, ZONE_SIZE)]), max_reward=1.0, lang_goal=self.template,
        )
        # an independent generator for the spawn yaws (drawn after actions)
        self._spawn_rng = np.random.default_rng(rng.integers(2**63))
        self.spawn_box(env)

    @staticmethod
    def _move(env, body, pose) -> None:
        env.client.resetBasePositionAndOrientation(body, [float(x) for x in pose[0]], [float(x) for x in pose[1]])
        env.client.resetBaseVelocity(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])

    def reward(self, env):
        reward, info = super().reward(env)
        self.spawn_box(env)
        return reward, info

    def spawn_box(self, env) -> None:
        """Hand out the next box when the spawn half of the workspace is empty; end the episode
        when boxes remain to be stacked but none is left to hand out."""
        if self.goals:
            empty = True
            for body, _ in self.goals[0].objs:
                y = env.pose(body)[0][1]
                empty = empty and (y < -0.5 or y > 0.0)
            if not self.to_spawn:
                self.goals = []
                return
            if empty:
                body = self.to_spawn.pop(0)
                theta = self._spawn_rng.random() * 2 * math.pi
                self._move(env, body, yaw_pose(SPAWN_POSITION, theta))
        env.step_simulation(SPAWN_SETTLE_STEPS)
