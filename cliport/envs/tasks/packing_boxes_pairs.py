"""packing-boxes-pairs (F.6): pack the boxes of one or two named colors into a brown container.

The container's volume is split into boxes with a random KD-tree (``split_volume``), so the
boxes of the instruction's colors exactly fill it; four distractor boxes of other colors, sized
like random leaves, lie around. Scoring is the 'zone' metric over the relevant boxes with a tight
height bound (0.0525 m), so a box stacked on another counts only in part.
"""
from __future__ import annotations

import numpy as np

from .. import assets
from ..task import COLORS, SceneError, Task, box_points, multiply, split_colors
from . import register

#: container extents: x and y uniform in [0.05, 0.3], z fixed at 0.05
CONTAINER_XY = (0.05, 0.3)
CONTAINER_Z = 0.05
#: thickness of the container's bottom plate (the container template's)
PLATE = 0.002
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def split_volume(size, rng: np.random.Generator, *, margin: float = 0.01, min_dim: float = 0.05,
                 inset: float = 0.01) -> list[np.ndarray]:
    """Split a container of extents ``size`` into leaf boxes with a random KD-tree.

    The root box runs from ``(inset, inset, 0)`` to ``(size_x - inset, size_y - inset, size_z)``
    in the container's corner frame. At each node the axes longer than ``2 * min_dim`` are the
    candidates (one is chosen uniformly); the cut is uniform in ``[min + min_dim, max - min_dim]``
    and the two children are separated by ``margin``. Nodes with no candidate axis are leaves.
    Returns the leaves depth first (lower child first), each ``[x0, y0, z0, x1, y1, z1]``.
    """
    size = np.asarray(size, dtype=np.float64)
    if size.shape != (3,) or np.any(size <= 0):
        raise ValueError(f"split_volume: size must be three positive extents, got {size.tolist()}")
    root = np.array([inset, inset, 0.0, size[0] - inset, size[1] - inset, size[2]])
    leaves: list[np.ndarray] = []
    stack = [root]
    while stack:
        box = stack.pop()
        extent = box[3:] - box[:3]
        axes = np.flatnonzero(extent > 2 * min_dim)
        if axes.size == 0:
            leaves.append(box)
            continue
        axis = int(axes[rng.integers(axes.size)])
        cut = box[axis] + min_dim + rng.random() * (extent[axis] - 2 * min_dim)
        low, high = box.copy(), box.copy()
        low[3 + axis] = cut - margin / 2
        high[axis] = cut + margin / 2
        stack.extend((high, low))  # low is popped (visited) first
    return leaves


def color_phrase(names) -> str:
    """'red and blue' for two colors, 'red' for one."""
    names = list(names)
    if len(names) == 2:
        return f"{names[0]} and {names[1]}"
    if len(names) == 1:
        return names[0]
    raise ValueError(f"expected one or two colors, got {names}")


def color_boxes(relevant, n_boxes: int, rng: np.random.Generator, every_named_color_present: bool = False) -> list:
    """A random one of the ``relevant`` color names for each of ``n_boxes`` boxes (the
    original's rule, under which a named color can be left without a box); with
    ``every_named_color_present`` one box is recolored with a color that got none."""
    colors = [relevant[int(rng.integers(len(relevant)))] for _ in range(n_boxes)]
    if every_named_color_present and len(set(colors)) < len(relevant):
        missing = next(c for c in relevant if c not in colors)
        colors[int(rng.integers(n_boxes))] = missing
    return colors


@register("packing-boxes-pairs-seen-colors", colors="seen")
@register("packing-boxes-pairs-unseen-colors", colors="unseen")
@register("packing-boxes-pairs-full", colors="full")
class PackingBoxesPairs(Task):
    max_steps = 20
    colors = "seen"
    template = "pack all the {colors} blocks into the brown box"
    completion = "done packing blocks."
    #: height bound of the zone metric (a tight bound discourages stacking boxes in the container)
    zone_z_max = 0.0525
    n_distractors = 4
    margin = 0.01
    min_object_dim = 0.05
    #: ``True`` puts each box's target at its slot resting on the container's bottom plate;
    #: ``False`` keeps the original's target, 2.5 cm above it (the leaf centre taken in the
    #: container's centre frame); only the oracle's place height differs
    rest_targets_on_bottom = True
    #: ``False`` (the original, the paper's benchmark): each box takes a random one of the named
    #: colors, so in about 16 % of scenes a named color has no box and the agent must ignore it;
    #: ``True`` recolors one box in that case, so every named color is present
    every_named_color_present = False

    def __init__(self, mode: str = "train", **options):
        super().__init__(mode, **options)
        self.zone_bounds[2, 1] = float(self.zone_z_max)

    def reset(self, env, rng: np.random.Generator) -> None:
        lo, hi = CONTAINER_XY
        zone_size = (lo + rng.random() * (hi - lo), lo + rng.random() * (hi - lo), CONTAINER_Z)
        zone_pose = self.random_pose_or_fail(env, zone_size, rng)
        half = np.asarray(zone_size) / 2
        container = assets.fill_template("container", DIM=zone_size, HALF=half)
        env.add_object(container, zone_pose, "fixed", size=zone_size)

        leaves = split_volume(zone_size, rng, margin=self.margin, min_dim=self.min_object_dim)
        names = split_colors(self.colors, self.mode)
        n_relevant = min(2, len(leaves))
        relevant = [names[i] for i in rng.choice(len(names), n_relevant, replace=False)]
        distractors = [c for c in names if c not in relevant]

        # Relevant boxes: one per leaf; the target is the leaf's slot in the container, the box
        # starts at a random free pose.
        box_colors = color_boxes(relevant, len(leaves), rng, self.every_named_color_present)
        objs, targets, points = [], [], {}
        for leaf, color in zip(leaves, box_colors):
            size = leaf[3:] - leaf[:3]
            slot = leaf[:3] + size / 2 - np.array([half[0], half[1], 0.0])
            if self.rest_targets_on_bottom:
                slot[2] = -half[2] + PLATE / 2 + size[2] / 2
            target = multiply(zone_pose, (slot, IDENTITY))
            pose = self.get_random_pose(env, size, rng)
            if pose[0] is None:
                raise SceneError(f"packing-boxes-pairs: no free space for a box of size {tuple(np.round(size, 3))}")
            body = env.add_object(assets.fill_template("box", DIM=size), pose, "rigid", color=COLORS[color], size=size)
            objs.append((body, 0.0))
            targets.append((np.asarray(target[0]), np.asarray(target[1])))
            points[body] = box_points(size)

        # Distractors, sized like random leaves, in the other colors; those that find no free
        # space are left out (as the original).
        for k in rng.choice(len(leaves), self.n_distractors):
            size = leaves[int(k)][3:] - leaves[int(k)][:3]
            pose = self.get_random_pose(env, size, rng)
            color = distractors[int(rng.integers(len(distractors)))]
            if pose[0] is None:
                continue
            env.add_object(assets.fill_template("box", DIM=size), pose, "rigid", color=COLORS[color], size=size)

        self.add_goal(
            objs, np.eye(len(objs)), targets, replace=False, rotations=True, metric="zone",
            params=(points, [(zone_pose, zone_size)]), max_reward=1.0,
            lang_goal=self.template.format(colors=color_phrase(relevant)),
        )
