"""Packing named objects into a brown box (F.7): the paper's packing-{seen,unseen}-google-objects-
{seq,group}, and offline stand-ins with built-in objects.

A brown box of random size (x, y ~ U[0.2, 0.35], z 0.05) is split by a random k-d tree into leaf
cells of at least 8 cm; one object per leaf is dropped at a random free pose (the Google objects
nearly upside down, as the original's quaternion mix-up did; the built-in ones slightly tilted),
with a uniform scale taken from its leaf's largest side.

* ``-seq``: distinct names; the first ``num_pack`` objects (1 .. n-1) are named one per step,
  each a 'zone' goal worth 1/num_pack ("pack the {obj} in the brown box").
* ``-group``: names with repetition; two distinct categories are repeated (two copies each): one
  is named ("pack all the {obj} objects in the brown box"), the other is a distractor group; one
  'zone' goal over every object of the named category.

Seen variants draw from every name in every mode; unseen variants draw from the training names in
train mode and from the disjoint held-out names in val/test.

Google variants need the Google Scanned Objects meshes (see ``cliport.envs.objects`` and
docs/objects.md); without them reset fails with a message saying what to provide. The
``packing-*-builtin-objects-*`` variants are **not the paper's tasks**: they run the same logic on
objects available offline (pybullet_data meshes and generated objects) so that the task runs and
is tested everywhere.
"""
from __future__ import annotations

import numpy as np

from .. import assets, objects
from ...geometry import quat_multiply
from ..task import Task, multiply
from . import register

SEQ_TEMPLATE = "pack the {obj} in the brown box"
GROUP_TEMPLATE = "pack all the {obj} objects in the brown box"
#: the original's "slight tilt" constant (x, y, z, w): -20 degrees about x
TILT = (-0.1736482, 0.0, 0.0, 0.9848078)

assets.register_template(
    "google-object",
    """<?xml version="1.0"?>
<robot name="google-object">
  <link name="baseLink">
    <contact><lateral_friction value="1.0"/><rolling_friction value="0.0001"/><inertia_scaling value="3.0"/></contact>
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.1"/>
      <inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><mesh filename="{FNAME}" scale="{SCALE0} {SCALE1} {SCALE2}"/></geometry>
      <material name="white"><color rgba="1 1 1 1"/></material></visual>
    <collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry><mesh filename="{FNAME}" scale="{SCALE0} {SCALE1} {SCALE2}"/></geometry></collision>
  </link>
</robot>
""",
)


def kd_leaves(size, rng: np.random.Generator, margin: float = 0.01, min_object_dim: float = 0.08) -> np.ndarray:
    """Leaf boxes ``[n, 6]`` (min xyz, max xyz, in the box frame with the origin at a corner) of
    the random k-d split of a container of ``size`` (F.6/F.7): the root spans (0.01, 0.01, 0) to
    (sx - 0.01, sy - 0.01, sz); a node splits along a random axis longer than 2 * min_object_dim,
    uniformly within [min + min_object_dim, max - min_object_dim], children ``margin`` apart."""
    leaves = []
    root = np.array([0.01, 0.01, 0.0, size[0] - 0.01, size[1] - 0.01, size[2]], dtype=np.float64)
    stack = [root]
    while stack:
        box = stack.pop(0)
        extent = box[3:] - box[:3]
        can = extent > 2 * min_object_dim
        if not can.any():
            leaves.append(box)
            continue
        axis = int(rng.choice(np.flatnonzero(can)))
        cut = rng.random() * (extent[axis] - 2 * min_object_dim) + box[axis] + min_object_dim
        a, b = box.copy(), box.copy()
        a[3 + axis] = cut - margin / 2
        b[axis] = cut + margin / 2
        stack[:0] = [a, b]  # depth first, first child first (the original's recursion order)
    return np.array(leaves)


def grid_points(lo, hi, spacing: float = 0.02) -> np.ndarray:
    """[3, N] sample points of the 'zone' metric over the box from ``lo`` to ``hi`` (body frame):
    each axis from lo up to (not including) hi in steps of ``spacing``, as the original's mesh grid."""
    axes = [np.arange(a, b, spacing) if b > a else np.array([a]) for a, b in zip(lo, hi)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.reshape(-1) for g in grid])


def _wfirst_product(a, b):
    """The original helper's product, which reads both (x, y, z, w) quaternions as (w, x, y, z)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 + y1 * w2 + z1 * x2 - x1 * z2, w1 * z2 + z1 * w2 + x1 * y2 - y1 * x2)


class PackingObjects(Task):
    """Options: ``catalog`` ("google" or "builtin"), ``split`` ("seen" or "unseen"), ``group``
    (False: -seq, True: -group), ``objects_dir`` (Google meshes folder; default
    ``$CLIPORT_GOOGLE_OBJECTS``), ``place_targets`` ("center": every object's target is the box
    centre, as the original; "slots": its own k-d leaf, kept clear of the walls, which packs
    instead of stacking; default: "center" for the Google objects, "slots" for the built-in ones),
    ``tilt`` ("original": the original's quaternion product that mixes up component orders, so
    objects drop nearly upside down; "slight": -20 degrees about x after the random yaw, as the
    original intended; default: "original" for the Google objects, the paper's benchmark,
    "slight" for the built-in ones), ``scale_factor``
    (Google meshes: uniform scale = largest leaf side x 5, as the original) and ``builtin_fit``
    (built-in objects: largest extent = largest leaf side x this)."""

    max_steps = 6
    #: the original's pick-and-place speed (0.01): the primitive leaves a released object at 1 mm
    #: per step for its first 2 cm, so the tip no longer drags it (docs/deviations.md, "Carry
    #: speed"); ``primitive_options={"speed": 0.004}`` gives the slower carry used before
    primitive_options: dict = {}
    completion = "done packing objects."
    catalog: str = "builtin"
    split: str = "seen"
    group: bool = False
    objects_dir: str | None = None
    place_targets: str | None = None
    tilt: str | None = None
    scale_factor: float = 5.0
    builtin_fit: float = 0.5
    container_xy: tuple = (0.2, 0.35)
    container_height: float = 0.05
    settle_after_load: int = 480

    def __init__(self, mode: str = "train", **options):
        super().__init__(mode, **options)
        if self.tilt is None:
            self.tilt = "original" if self.catalog == "google" else "slight"

    def object_names(self) -> tuple[str, ...]:
        return objects.object_names(self.catalog, self.split, self.mode)

    def reset(self, env, rng: np.random.Generator) -> None:
        if self.place_targets is None:
            self.place_targets = "center" if self.catalog == "google" else "slots"
        if self.place_targets not in ("center", "slots"):
            raise ValueError(f"place_targets must be 'center' or 'slots', got {self.place_targets!r}")
        if self.tilt not in ("slight", "original"):
            raise ValueError(f"tilt must be 'slight' or 'original', got {self.tilt!r}")
        names = self.object_names()
        if self.catalog == "google":
            objects.google_objects_folder(self.objects_dir)  # fail early with what to provide

        lo, hi = self.container_xy
        zone_size = (float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi)), float(self.container_height))
        zone_pose = self.random_pose_or_fail(env, zone_size, rng)
        half = tuple(s / 2 for s in zone_size)
        env.add_object(assets.fill_template("container", DIM=zone_size, HALF=half), zone_pose, category="fixed",
                       size=zone_size)

        leaves = kd_leaves(zone_size, rng)
        chosen, category = self.choose_objects(names, len(leaves), rng)
        placed = []  # (body, name, points, slot pose)
        for i, name in enumerate(chosen):
            leaf = leaves[i]
            size = leaf[3:] - leaf[:3]
            pose = self.random_pose_or_fail(env, size, rng)
            if self.tilt == "slight":
                rot = quat_multiply(pose[1], TILT)
            else:
                rot = _wfirst_product(pose[1], TILT)
            drop = ((pose[0][0], pose[0][1], pose[0][2] + 0.05), rot)
            body, points = self._load(env, name, float(size.max()), drop)
            centre = (leaf[:3] + leaf[3:]) / 2 - np.array([zone_size[0] / 2, zone_size[1] / 2, zone_size[2] / 2])
            # keep the object's footprint (aligned with the box by the oracle) inside the walls
            reach = float(np.abs(points[:2]).max()) + 0.005
            for axis in (0, 1):
                room = max(0.0, zone_size[axis] / 2 - 0.002 - reach)
                centre[axis] = float(np.clip(centre[axis], -room, room))
            slot = multiply(zone_pose, (centre, np.array([0.0, 0.0, 0.0, 1.0])))
            placed.append((body, name, points, slot))
        env.step_simulation(self.settle_after_load)
        self.set_goals(placed, category, zone_pose, zone_size, rng)

    # -- variants -------------------------------------------------------------------------------

    def choose_objects(self, names, k: int, rng: np.random.Generator):
        """(names of the k objects, named category or None)."""
        if not self.group:
            k = min(k, len(names))
            return [names[int(j)] for j in rng.choice(len(names), k, replace=False)], None
        if len(names) < 2:
            raise ValueError("the group variant needs at least two object names")
        chosen = [names[int(j)] for j in rng.choice(len(names), k, replace=True)]
        repeat, distractor = (names[int(j)] for j in rng.choice(len(names), 2, replace=False))
        n_rep = 2
        chosen[:n_rep] = [repeat] * n_rep
        chosen[n_rep:2 * n_rep] = [distractor] * n_rep
        return chosen[:k], repeat

    def set_goals(self, placed, category, zone_pose, zone_size, rng) -> None:
        zones = [(zone_pose, zone_size)]
        if not self.group:
            num_pack = int(rng.integers(1, len(placed))) if len(placed) > 1 else 1
            for body, name, points, slot in placed[:num_pack]:
                target = zone_pose if self.place_targets == "center" else (slot[0], zone_pose[1])
                self.add_goal([(body, 0.0)], np.ones((1, 1)), [target], replace=False, rotations=True, metric="zone",
                              params=({body: points}, zones), max_reward=1.0 / num_pack,
                              lang_goal=SEQ_TEMPLATE.format(obj=name))
            self.max_steps = num_pack + 1
            return
        members = [(body, points, slot) for body, name, points, slot in placed if name == category]
        targets = [zone_pose if self.place_targets == "center" else (slot[0], zone_pose[1]) for _, _, slot in members]
        self.add_goal([(body, 0.0) for body, _, _ in members], np.eye(len(members)), targets, replace=False,
                      rotations=True, metric="zone", params=({body: pts for body, pts, _ in members}, zones),
                      max_reward=1.0, lang_goal=GROUP_TEMPLATE.format(obj=category))
        self.max_steps = len(members) + 1

    # -- loading ------------------------------------------------------------------------------

    def _load(self, env, name: str, leaf_max: float, pose):
        if self.catalog == "google":
            mesh, texture = objects.google_object_files(name, self.objects_dir)
            scale = leaf_max * self.scale_factor
            urdf = assets.fill_template("google-object", FNAME=str(mesh), SCALE=(scale, scale, scale))
            verts = objects.mesh_vertices(mesh) * scale
            body = env.add_object(urdf, pose, size=tuple(verts.max(0) - verts.min(0)))
            tex = env.client.loadTexture(str(texture))
            env.client.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1])
            return body, grid_points(verts.min(0), verts.max(0))
        extent = leaf_max * self.builtin_fit
        g = extent / objects.REFERENCE_EXTENT
        body = env.add_object(objects.builtin_object_urdf(name), pose, scale=g, size=objects.builtin_object_size(name) * g)
        half = objects.builtin_object_size(name) * g / 2
        return body, grid_points(-half, half)


for _split in ("seen", "unseen"):
    for _kind in ("seq", "group"):
        register(f"packing-{_split}-google-objects-{_kind}", catalog="google", split=_split,
                 group=_kind == "group")(PackingObjects)
        register(f"packing-{_split}-builtin-objects-{_kind}", catalog="builtin", split=_split,
                 group=_kind == "group")(PackingObjects)
