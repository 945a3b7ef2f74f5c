"""Task base class: goal steps, rewards, the scripted oracle and pose sampling (E.7, E.8), and
the color lists with their seen/unseen/full split rule (F.0, F.11).

A task is a subclass of ``Task`` whose ``reset(env, rng)`` loads its objects through
``env.add_object`` and appends goal steps with ``add_goal``. Every random draw comes from the
``rng`` passed in (a ``numpy.random.Generator`` seeded from the episode seed). See
docs/adding-a-task.md for a worked example.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import CliportError
from ..geometry import PIXEL_SIZE, TASK_BOUNDS, pix_to_xyz, yaw_from_quat

# ---------------------------------------------------------------------------------------------
# colors (F.0)

_RGB255 = {
    "blue": (78, 121, 167),
    "red": (255, 87, 89),
    "green": (89, 169, 79),
    "orange": (242, 142, 43),
    "yellow": (237, 201, 72),
    "purple": (176, 122, 161),
    "pink": (255, 157, 167),
    "cyan": (118, 183, 178),
    "brown": (156, 117, 95),
    "white": (255, 255, 255),
    "gray": (186, 176, 172),
}
#: name -> RGB in 0..1, in the original's order
COLORS: dict[str, tuple[float, float, float]] = {k: tuple(c / 255.0 for c in v) for k, v in _RGB255.items()}
TRAIN_COLORS: tuple[str, ...] = ("blue", "red", "green", "yellow", "brown", "gray", "cyan")
EVAL_COLORS: tuple[str, ...] = ("blue", "red", "green", "orange", "purple", "pink", "white")
#: union of both lists, in COLORS order (the original used Python set order, which is not fixed)
ALL_COLORS: tuple[str, ...] = tuple(c for c in COLORS if c in TRAIN_COLORS or c in EVAL_COLORS)
SPLITS = ("seen", "unseen", "full")
MODES = ("train", "val", "test")


def split_colors(split: str, mode: str) -> list[str]:
    """Color names a task may use: ``seen`` -> TRAIN_COLORS always; ``unseen`` -> TRAIN_COLORS
    in train mode, EVAL_COLORS otherwise; ``full`` -> all 11 colors. Returns a new list."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if split == "seen":
        return list(TRAIN_COLORS)
    if split == "unseen":
        return list(TRAIN_COLORS if mode == "train" else EVAL_COLORS)
    if split == "full":
        return list(ALL_COLORS)
    raise ValueError(f"color split must be one of {SPLITS}, got {split!r}")


def rgba(name_or_rgb, alpha: float = 1.0) -> tuple[float, float, float, float]:
    """RGBA (0..1) of a color name or an RGB triple."""
    rgb = COLORS[name_or_rgb] if isinstance(name_or_rgb, str) else tuple(float(c) for c in name_or_rgb)
    return (*rgb[:3], alpha)


# ---------------------------------------------------------------------------------------------
# poses


Pose = tuple  # (position (3,), quaternion xyzw (4,))


def _quat_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _quat_rotate(q, v):
    qv = np.array([v[0], v[1], v[2], 0.0])
    conj = np.array([-q[0], -q[1], -q[2], q[3]])
    return _quat_mul(_quat_mul(q, qv), conj)[:3]


def multiply(a: Pose, b: Pose) -> Pose:
    """Compose poses: ``a * b``."""
    pa, qa = np.asarray(a[0], dtype=np.float64), np.asarray(a[1], dtype=np.float64)
    pb, qb = np.asarray(b[0], dtype=np.float64), np.asarray(b[1], dtype=np.float64)
    return pa + _quat_rotate(qa, pb), _quat_mul(qa, qb)


def invert(a: Pose) -> Pose:
    p, q = np.asarray(a[0], dtype=np.float64), np.asarray(a[1], dtype=np.float64)
    qi = np.array([-q[0], -q[1], -q[2], q[3]]) / float(q @ q)
    return -_quat_rotate(qi, p), qi


def apply(pose: Pose, points: np.ndarray) -> np.ndarray:
    """Transform points [3, N] (or [3]) by ``pose``."""
    p, q = np.asarray(pose[0], dtype=np.float64), np.asarray(pose[1], dtype=np.float64)
    x, y, z, w = q / np.linalg.norm(q)
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 1:
        return rot @ pts + p
    return rot @ pts + p[:, None]


def yaw_pose(position, yaw: float) -> Pose:
    return np.asarray(position, dtype=np.float64), np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


def box_points(dims, spacing: float = 0.02) -> np.ndarray:
    """[3, N] grid of sample points over a box of extents ``dims`` centred at the origin, each
    axis from -d/2 up to (not including) d/2 in steps of ``spacing`` (the 'zone' metric)."""
    axes = [np.arange(-d / 2, d / 2, spacing) for d in dims]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.reshape(-1) for g in grid])


def erode_square(mask: np.ndarray, k: int) -> np.ndarray:
    """Binary erosion with a k x k square (anchor at k // 2, outside the image counts as set),
    computed as two running minimums (the same as OpenCV's ``erode`` with ``np.ones((k, k))``)."""
    from scipy import ndimage

    m = mask.astype(np.uint8)
    for axis in (0, 1):  # scipy's window [i - k//2, i + k - 1 - k//2] is OpenCV's default anchor
        m = ndimage.minimum_filter1d(m, size=k, axis=axis, mode="constant", cval=1)
    return m.astype(bool)


# ---------------------------------------------------------------------------------------------
# goals


@dataclass
class Goal:
    """One goal step (E.7).

    ``objs``: [(body id, symmetry radians)]; ``matches``: n_objs x n_targets 0/1 matrix of
    allowed targets; ``targets``: target poses; ``replace``: a target may be reused;
    ``rotations``: the oracle rotates the end effector; ``metric``: 'pose' or 'zone';
    ``params``: for 'zone', ``(object_points {id: [3, N]}, [(zone_pose, zone_size)])``;
    ``max_reward``: weight of this step; ``lang_goal``: its instruction.
    """

    objs: list[tuple[int, float]]
    matches: np.ndarray
    targets: list[Pose]
    replace: bool
    rotations: bool
    metric: str
    params: Any
    max_reward: float
    lang_goal: str

    def __post_init__(self):
        self.matches = np.asarray(self.matches, dtype=np.int64)
        if self.matches.shape != (len(self.objs), len(self.targets)):
            raise ValueError(
                f"goal matches has shape {self.matches.shape}, expected (n_objs, n_targets) = "
                f"({len(self.objs)}, {len(self.targets)})"
            )
        if self.metric not in ("pose", "zone"):
            raise ValueError(f"goal metric must be 'pose' or 'zone', got {self.metric!r}")
        if self.metric == "zone":
            if not (isinstance(self.params, (tuple, list)) and len(self.params) == 2):
                raise ValueError("a 'zone' goal needs params = (object_points, [(zone_pose, zone_size)])")


class SceneError(CliportError, RuntimeError):
    """Raised by a task's reset when a scene cannot be built (for example no free space for an
    object); the environment then rebuilds the scene with the next draws of the same generator."""


class Task:
    """Base class of every task. Class attributes are the defaults of E.7; subclasses override
    them and implement ``reset``.

    Lifecycle: the environment creates a fresh task per episode, rebuilds the simulation, calls
    ``reset(env, rng)``, then after every action ``reward(env)`` and ``done()``.
    """

    #: actions per episode (``reset`` may change it)
    max_steps: int = 10
    #: 'pick_place' or 'push' (see primitives.py); options passed to the primitive
    primitive: str = "pick_place"
    primitive_options: dict = {}
    #: 'suction' or 'spatula'
    ee: str = "suction"
    pos_eps: float = 0.01
    rot_eps: float = math.radians(15)
    #: physics rate (Hz)
    hz: int = 480
    #: 6-DoF task (the oracle keeps full object orientation)
    sixdof: bool = False
    #: instruction once every goal is done
    completion: str = "task completed."
    #: erode the oracle's pick mask by one pixel before sampling (falls back to the full mask
    #: when erosion leaves nothing); ``False`` samples the whole mask as the original did
    erode_pick_mask: bool = True
    #: physics options this task's oracle needs instead of the original's
    #: (``environment.ORIGINAL_PHYSICS``): ``contact_hold``, ``tool_mount``
    physics: dict = {}

    def __init__(self, mode: str = "train", **options):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        self.options = dict(options)
        self.bounds = TASK_BOUNDS.copy()
        self.zone_bounds = TASK_BOUNDS.copy()
        self.pix_size = PIXEL_SIZE
        self.goals: list[Goal] = []
        self.progress = 0.0
        self._rewards = 0.0
        self.max_steps = type(self).max_steps
        self.primitive_options = dict(type(self).primitive_options)
        for key, value in options.items():
            if not hasattr(self, key):
                raise TypeError(f"{type(self).__name__} has no option {key!r}")
            setattr(self, key, value)

    # -- to implement ------------------------------------------------------------------------

    def reset(self, env, rng: np.random.Generator) -> None:
        """Load the scene through ``env`` and fill ``self.goals`` (via ``add_goal``)."""
        raise NotImplementedError

    # -- goals -------------------------------------------------------------------------------

    def add_goal(self, objs, matches, targets, *, replace: bool, rotations: bool, metric: str,
                 params=None, max_reward: float, lang_goal: str) -> Goal:
        goal = Goal(list(objs), matches, list(targets), replace, rotations, metric, params, float(max_reward), lang_goal)
        self.goals.append(goal)
        return goal

    @property
    def lang_goals(self) -> list[str]:
        return [g.lang_goal for g in self.goals]

    @property
    def lang_goal(self) -> str:
        """The current instruction, or the completion text when no goal is left."""
        return self.goals[0].lang_goal if self.goals else self.completion

    # -- reward ------------------------------------------------------------------------------

    def is_match(self, pose0: Pose, pose1: Pose, symmetry: float) -> bool:
        """xy distance below ``pos_eps`` and yaw error (mod ``symmetry``) below ``rot_eps``."""
        d = np.asarray(pose0[0][:2], dtype=np.float64) - np.asarray(pose1[0][:2], dtype=np.float64)
        if float(np.linalg.norm(d)) >= self.pos_eps:
            return False
        if symmetry <= 0:
            return True
        yaw0, yaw1 = yaw_from_quat(pose0[1]), yaw_from_quat(pose1[1])
        err = abs(yaw0 - yaw1) % symmetry
        err = min(err, symmetry - err)
        return err < self.rot_eps

    def step_reward(self, env, goal: Goal) -> float:
        if goal.metric == "pose":
            reward = 0.0
            for i, (obj, symmetry) in enumerate(goal.objs):
                pose = env.pose(obj)
                for j in np.flatnonzero(goal.matches[i]):
                    if self.is_match(pose, goal.targets[j], symmetry):
                        reward += goal.max_reward / len(goal.objs)
                        break
            return reward
        object_points, zones = goal.params
        total, inside = 0, 0
        for obj, _ in goal.objs:
            pts = np.asarray(object_points[obj], dtype=np.float64)
            world = apply(env.pose(obj), pts)
            hit = np.zeros(pts.shape[1], dtype=bool)
            for zone_pose, zone_size in zones:
                local = apply(invert(zone_pose), world)
                hit |= (
                    (np.abs(local[0]) < zone_size[0] / 2)
                    & (np.abs(local[1]) < zone_size[1] / 2)
                    & (local[2] < self.zone_bounds[2, 1])
                )
            total += pts.shape[1]
            inside += int(hit.sum())
        return goal.max_reward * inside / total if total else 0.0

    def reward(self, env) -> tuple[float, dict]:
        """Delta reward of the last action (E.7): progress + current step's reward minus what
        was already given; then pops the current goal when it is complete."""
        if not self.goals:
            return 0.0, {"step_reward": 0.0, "progress": self.progress}
        goal = self.goals[0]
        step_reward = self.step_reward(env, goal)
        delta = self.progress + step_reward - self._rewards
        self._rewards = self.progress + step_reward
        if abs(goal.max_reward - step_reward) < 0.01:
            self.progress += goal.max_reward
            self.goals.pop(0)
        return delta, {"step_reward": step_reward, "progress": self.progress}

    def done(self) -> bool:
        return not self.goals or self._rewards > 0.99

    @property
    def score(self) -> float:
        return self._rewards

    # -- pose sampling -----------------------------------------------------------------------

    def get_random_pose(self, env, size, rng: np.random.Generator):
        """A random free (position, quaternion) for an object of footprint ``size`` (E.7), or
        ``(None, None)`` when no free space is left.

        Free space is every cell of the task bounds that no object's top-down footprint covers,
        eroded by the object's diagonal (the original's rule). The original read the footprints
        from the rendered oracle view; they are computed here from the objects' visual geometry
        (``env.occupied_cells``), so the same seed builds the same scene whatever renderer draws
        the observations."""
        free = ~env.occupied_cells()
        free[0, :] = free[:, 0] = free[-1, :] = free[:, -1] = False
        k = int(round(math.sqrt(size[0] ** 2 + size[1] ** 2) / self.pix_size))
        if k > 1:
            free = erode_square(free, k)
        cells = np.flatnonzero(free)
        if cells.size == 0:
            return None, None
        cell = int(cells[rng.integers(cells.size)])
        pix = np.unravel_index(cell, free.shape)
        pos = pix_to_xyz(pix, 0.0, self.bounds, self.pix_size)
        pos = np.array([pos[0], pos[1], size[2] / 2.0])
        yaw = rng.random() * 2 * math.pi
        return yaw_pose(pos, yaw)

    def random_pose_or_fail(self, env, size, rng: np.random.Generator):
        """``get_random_pose`` that raises ``SceneError`` when there is no free space."""
        pose = self.get_random_pose(env, size, rng)
        if pose[0] is None:
            raise SceneError(f"{type(self).__name__}: no free space for an object of size {tuple(size)}")
        return pose

    # -- oracle ------------------------------------------------------------------------------

    def oracle(self, env, rng: np.random.Generator):
        """The greedy expert of E.8: ``(pick_pose, place_pose)`` or ``None`` when no goal is
        left or no object to move is visible (then the goals are cleared, as the original)."""
        if not self.goals:
            return None
        _, hmap, mask = env.get_true_image()
        goal = self.goals[0]
        matches = goal.matches.copy()
        poses = [env.pose(obj) for obj, _ in goal.objs]
        if not goal.replace:
            for i, (_, symmetry) in enumerate(goal.objs):
                for j in np.flatnonzero(goal.matches[i]):
                    if self.is_match(poses[i], goal.targets[j], symmetry):
                        matches[i, :] = 0
                        matches[:, j] = 0
        nn_dists, nn_targets = [], []
        for i in range(len(goal.objs)):
            cand = np.flatnonzero(matches[i])
            if cand.size:
                xyz = np.array([goal.targets[j][0] for j in cand], dtype=np.float64)
                dists = np.linalg.norm(xyz - np.asarray(poses[i][0])[None], axis=1)
                k = int(np.argmin(dists))
                nn_dists.append(float(dists[k]))
                nn_targets.append(int(cand[k]))
            else:
                nn_dists.append(0.0)
                nn_targets.append(-1)
        order = [i for i in np.argsort(nn_dists, kind="stable")[::-1] if nn_dists[i] > 0]
        pick_i, pick_mask = None, None
        for i in order:
            m = mask == goal.objs[i][0]
            if m.any():
                pick_i, pick_mask = i, m
                break
        if pick_i is None:
            self.goals = []
            return None
        if self.erode_pick_mask:
            eroded = erode_square(pick_mask, 3)
            if eroded.any():
                pick_mask = eroded
        cells = np.flatnonzero(pick_mask)
        pix = np.unravel_index(int(cells[rng.integers(cells.size)]), pick_mask.shape)
        pick_pose = (np.asarray(pix_to_xyz(pix, hmap, self.bounds, self.pix_size)), np.array([0.0, 0.0, 0.0, 1.0]))
        target = goal.targets[nn_targets[pick_i]]
        obj_pose = poses[pick_i]
        if not self.sixdof:
            obj_pose = yaw_pose(obj_pose[0], yaw_from_quat(obj_pose[1]))
        obj_to_pick = multiply(invert(obj_pose), pick_pose)
        place_pose = multiply(target, obj_to_pick)
        if not goal.rotations:
            place_pose = (place_pose[0], np.array([0.0, 0.0, 0.0, 1.0]))
        return pick_pose, (np.asarray(place_pose[0]), np.asarray(place_pose[1]))
