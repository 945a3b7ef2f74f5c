"""The simulated workspace as a gymnasium environment.

``CliportEnv(task, mode)``: a UR5 with a suction cup or spatula over a 0.5 x 1 m table, three
RealSense D415 cameras fused into an orthographic 320x160 color + height observation, and one
task. Each ``reset(seed=s)`` rebuilds the scene from scratch with every random draw taken from
one ``numpy.random.Generator`` seeded by ``s``; one ``step`` executes one pick-and-place (or
push) given as world poses.
"""
from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet
from gymnasium import spaces
from pybullet_utils import bullet_client

from ..geometry import BOUNDS, IMAGE_SHAPE, pixel_pose, quat_from_yaw
from ..io import quiet_native_output
from . import assets, renderers
from .observer import Observer
from .renderers import RENDERERS, default_renderer
from .grippers import END_EFFECTORS, TOOL_MOUNTS, robot_urdf
from .primitives import PRIMITIVES
from .robot import UR5
from .task import SceneError, Task

YAW_LIMIT = math.pi
POSITION_LOW = np.array([BOUNDS[0, 0], BOUNDS[1, 0], BOUNDS[2, 0]], dtype=np.float32)
POSITION_HIGH = np.array([BOUNDS[0, 1], BOUNDS[1, 1], BOUNDS[2, 1]], dtype=np.float32)
ACTION_LOW = np.append(POSITION_LOW, -YAW_LIMIT).astype(np.float32)
ACTION_HIGH = np.append(POSITION_HIGH, YAW_LIMIT).astype(np.float32)
def pose_to_action(pose0, pose1) -> dict[str, np.ndarray]:
    """World poses ``(position, quaternion xyzw)`` -> action dict ``{"pick", "place"}``."""
    from ..geometry import yaw_from_quat

    def one(pose):
        pos = np.asarray(pose[0], dtype=np.float64)
        return np.array([pos[0], pos[1], pos[2], yaw_from_quat(pose[1])], dtype=np.float32)

    return {"pick": one(pose0), "place": one(pose1)}


def pixel_action(pick_pixel, place_pixel, height: np.ndarray, pick_theta: float = 0.0, place_theta: float = 0.0,
                 bounds=BOUNDS) -> dict[str, np.ndarray]:
    """Pixel action ``(u, v)`` + image rotation ``theta`` (radians; the place angle absolute,
    not relative to the pick) -> world action, with the policy's calibration
    (:func:`cliport.geometry.pixel_pose`, which :meth:`PickPlacePolicy.act` uses too: position
    from the heightmap, world yaw = -theta, not wrapped)."""
    return {"pick": pixel_pose(pick_pixel, height, pick_theta, bounds).astype(np.float32),
            "place": pixel_pose(place_pixel, height, place_theta, bounds).astype(np.float32)}


#: The physics of the original code: descents that touch something keep pressing toward their
#: next target, and the tool is separate bodies held to the flange by constraints. A task's
#: ``physics`` attribute overrides these where its oracle needs it (see docs/deviations.md).
ORIGINAL_PHYSICS: dict[str, Any] = {"contact_hold": False, "tool_mount": "constraint"}


class CliportEnv(gym.Env):
    """Language-conditioned tabletop pick-and-place (see the module docstring).

    Options: ``renderer`` 'tiny' (TinyRenderer: the original benchmark's images), 'egl' (the
    EGL plugin: about 5x faster, other shading) or 'auto' (EGL when it loads, else
    TinyRenderer); ``None`` (the default) takes :func:`default_renderer` ('tiny' unless
    ``$CLIPORT_RENDERER`` names another);
    ``record_cameras`` puts the raw camera images in ``info["cameras"]``; ``hz`` overrides the
    task's physics rate; ``settle_steps`` caps the steps waiting for objects to come to rest
    after an action; ``max_reset_attempts`` bounds scene rebuilds; ``task_options`` are passed
    to the task's constructor.

    Physics options (recorded in ``info["physics"]``, and so with every dataset):
    ``contact_hold`` True commands the arm's current joint angles when a descent touches
    something; False (the original) leaves the motors on the descent's next target until the
    next motion. ``tool_mount`` 'rigid' makes the suction cup or spatula links of the robot
    URDF; 'constraint' (the original) loads them as separate bodies held to the flange by fixed
    constraints with the original's maximum forces (see ``grippers``). ``None`` (the default)
    takes the task's own: the original's (:data:`ORIGINAL_PHYSICS`) unless the task's
    ``physics`` attribute eases one for its oracle (the rope tasks keep the rigid tool).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, task: str | type[Task], mode: str = "train", *, render_mode: str | None = "rgb_array",
                 renderer: str | None = None, record_cameras: bool = False, hz: int | None = None,
                 settle_steps: int = 2400, max_reset_attempts: int = 10, task_options: dict | None = None,
                 contact_hold: bool | None = None, tool_mount: str | None = None):
        from .tasks import get_task

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        renderer = default_renderer() if renderer is None else renderer
        if renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {RENDERERS}, got {renderer!r}")
        if contact_hold is not None and not isinstance(contact_hold, (bool, np.bool_)):
            raise TypeError(f"contact_hold must be True, False or None (the task's), got {contact_hold!r}")
        if tool_mount is not None and tool_mount not in TOOL_MOUNTS:
            raise ValueError(f"tool_mount must be one of {TOOL_MOUNTS} or None (the task's), got {tool_mount!r}")
        if isinstance(task, str):
            self.task_id = task
            self._task_cls, base_options = get_task(task)
        elif isinstance(task, type) and issubclass(task, Task):
            self.task_id = getattr(task, "task_id", task.__name__)
            self._task_cls, base_options = task, {}
        else:
            raise TypeError(f"task must be a task id or a Task subclass, got {task!r}")
        self._task_options = {**base_options, **(task_options or {})}
        self.mode = mode
        self.task: Task = self._task_cls(mode=mode, **self._task_options)
        self.render_mode = render_mode
        self.record_cameras = bool(record_cameras)
        self.hz = int(hz or self.task.hz)
        self.settle_steps = int(settle_steps)
        self.max_reset_attempts = int(max_reset_attempts)
        physics = {**ORIGINAL_PHYSICS, **self.task.physics}
        self.contact_hold = bool(physics["contact_hold"] if contact_hold is None else contact_hold)
        self.tool_mount = str(physics["tool_mount"] if tool_mount is None else tool_mount)
        if self.tool_mount not in TOOL_MOUNTS:
            raise ValueError(f"task {self.task_id!r}: physics tool_mount must be one of {TOOL_MOUNTS}, "
                             f"got {self.tool_mount!r}")
        rows, cols = IMAGE_SHAPE
        self.observation_space = spaces.Dict(
            {
                "color": spaces.Box(0, 255, (rows, cols, 3), dtype=np.uint8),
                "height": spaces.Box(0.0, float(BOUNDS[2, 1]), (rows, cols), dtype=np.float32),
            }
        )
        self.action_space = spaces.Dict(
            {
                "pick": spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32),
                "place": spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32),
            }
        )
        with quiet_native_output():  # "argv[0]="
            self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        self.renderer, flag = renderers.load(self.client, renderer, id(self))
        self.observer = Observer(self.client, self.renderer, flag)
        self.robot: UR5 | None = None
        self.ee = None
        self.obj_ids: dict[str, list[int]] = {"fixed": [], "rigid": [], "deformable": []}
        self.object_sizes: dict[int, tuple[float, float, float]] = {}
        self.object_colors: dict[int, tuple[float, float, float, float]] = {}
        self.sim_steps = 0
        self.steps = 0
        self.seed_used: int | None = None
        self._rng: np.random.Generator | None = None
        self._oracle_rng: np.random.Generator | None = None
        self._sources: dict[int, tuple[str, float]] = {}
        self._failure = None
        self._closed = False

    @property
    def physics(self) -> dict[str, Any]:
        """The physics options this environment simulates with (recorded with datasets)."""
        return {"contact_hold": self.contact_hold, "tool_mount": self.tool_mount}

    # -- set-up -------------------------------------------------------------------------------

    def _build_scene(self, rng: np.random.Generator) -> None:
        c = self.client
        c.resetSimulation()
        c.setPhysicsEngineParameter(deterministicOverlappingPairs=1, fixedTimeStep=1.0 / self.hz)
        c.setGravity(0, 0, -9.8)
        c.setTimeStep(1.0 / self.hz)
        self.obj_ids = {"fixed": [], "rigid": [], "deformable": []}
        self.object_sizes = {}
        self.object_colors = {}
        self.observer.new_scene()
        self._sources = {}
        self._drawn_meshes = {}
        self.plane_id = c.loadURDF(assets.path("plane"), [0, 0, -0.001], useFixedBase=True)
        self.workspace_id = c.loadURDF(assets.path("workspace"), [0.5, 0, 0], useFixedBase=True)
        ee_cls = END_EFFECTORS.get(self.task.ee)
        if ee_cls is None:
            raise ValueError(f"task {self.task_id!r}: unknown end effector {self.task.ee!r}; known: {sorted(END_EFFECTORS)}")
        self.robot = UR5(c, assets.path(robot_urdf(ee_cls, self.tool_mount)))
        self.ee = ee_cls(c, self.robot, lambda: self.obj_ids["rigid"], mount=self.tool_mount)
        self.task.reset(self, rng)

    # -- API used by tasks -----------------------------------------------------------------------

    def add_object(self, urdf: str, pose, category: str = "rigid", *, color=None, size=None,
                   scale: float = 1.0) -> int:
        """Load ``urdf`` at ``pose`` and register it as 'rigid' (can be grasped), 'fixed' (static)
        or 'deformable'. ``color`` (RGB or RGBA, 0..1) recolors every visual shape; ``size``
        (extents) is reported in ``info["objects"]``."""
        if category not in self.obj_ids:
            raise ValueError(f"object category must be one of {sorted(self.obj_ids)}, got {category!r}")
        pos, rot = pose
        body = self.client.loadURDF(
            assets.distinct_meshes(str(urdf), float(scale), self._drawn_meshes), [float(x) for x in pos], [float(x) for x in rot],
            useFixedBase=category == "fixed", globalScaling=scale,
        )
        if color is not None:
            self.set_color(body, color)
        self._sources[body] = (str(urdf), float(scale))
        self.obj_ids[category].append(body)
        if size is not None:
            self.object_sizes[body] = tuple(float(s) for s in size)
        self.observer.moved()
        return body

    def set_color(self, body: int, color) -> None:
        """Recolor every visual shape of ``body`` (RGB or RGBA, 0..1); remembered in
        ``object_colors`` (PyBullet's getVisualShapeData keeps reporting the URDF color)."""
        rgba = tuple(float(x) for x in color) + ((1.0,) if len(color) == 3 else ())
        for shape in self.client.getVisualShapeData(body):
            self.client.changeVisualShape(body, shape[1], rgbaColor=rgba)
        self.object_colors[body] = rgba

    def all_object_ids(self) -> list[int]:
        return [i for ids in self.obj_ids.values() for i in ids]

    def pose(self, body: int):
        pos, rot = self.client.getBasePositionAndOrientation(body)
        return np.asarray(pos, dtype=np.float64), np.asarray(rot, dtype=np.float64)

    def sim_step(self) -> None:
        self.client.stepSimulation()
        self.sim_steps += 1
        self.observer.moved()

    def step_simulation(self, n: int) -> None:
        for _ in range(int(n)):
            self.sim_step()

    def is_static(self, threshold: float = 5e-3) -> bool:
        for body in self.obj_ids["rigid"]:
            v, _ = self.client.getBaseVelocity(body)
            if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] >= threshold * threshold:
                return False
        return True

    def settle(self, max_steps: int | None = None, min_steps: int = 0) -> bool:
        """Step ``min_steps`` steps, then until every rigid object moves slower than 5 mm/s
        (checked every step), at most ``max_steps`` steps in all; returns whether the scene
        came to rest."""
        limit = self.settle_steps if max_steps is None else int(max_steps)
        for _ in range(min(min_steps, limit)):
            self.sim_step()
        for _ in range(max(0, limit - min_steps)):
            if self.is_static():
                return True
            self.sim_step()
        return self.is_static()

    @property
    def cameras(self):
        """The three D415 cameras, as this renderer samples them (see :class:`Observer`)."""
        return self.observer.cameras

    @property
    def oracle_camera(self):
        return self.observer.oracle_camera

    def get_true_image(self):
        """Privileged top-down view (E.7): ``(color uint8, height float32, mask int32)`` over
        the task bounds (:meth:`Observer.true_image`)."""
        return self.observer.true_image()

    def footprint(self, body: int) -> np.ndarray:
        """bool [320, 160] over the task bounds: the cells under ``body``'s visual shapes at its
        current pose, computed from its geometry (``footprint.body_footprint``), never from a
        rendering, so it is the same under every renderer."""
        return self.observer.footprint(body, self._sources.get(body, (None, 1.0)))

    def occupied_cells(self) -> np.ndarray:
        """bool [320, 160]: the cells under any object of the scene (see ``footprint``)."""
        return self.observer.occupied_cells(self.all_object_ids(), self._sources)

    # -- observations ------------------------------------------------------------------------------

    def render_cameras(self) -> list[dict[str, Any]]:
        """Raw images of the three D415 cameras: ``[{name, color, depth, segmentation}]``."""
        return self.observer.render_cameras(self._rng)

    def _observe(self):
        return self.observer.observe(self._rng)

    def _objects(self) -> dict[int, tuple]:
        out = {}
        for body in self.all_object_ids():
            pos, rot = self.client.getBasePositionAndOrientation(body)
            size = self.object_sizes.get(body)
            if size is None:
                shapes = self.client.getVisualShapeData(body)
                size = tuple(float(x) for x in shapes[0][3]) if shapes else (0.0, 0.0, 0.0)
            out[int(body)] = (tuple(float(x) for x in pos), tuple(float(x) for x in rot), size)
        return out

    def _info(self, **extra) -> dict[str, Any]:
        info = {
            "task": self.task_id,
            "mode": self.mode,
            "seed": self.seed_used,
            "lang_goal": self.task.lang_goal,
            "score": float(self.task.score),
            "success": bool(self.task.score > 0.99),
            "renderer": self.renderer,
            "physics": self.physics,
            "max_steps": int(self.task.max_steps),
            "steps": int(self.steps),
            "sim_steps": int(self.sim_steps),
            "objects": self._objects(),
        }
        shots = self.observer.last_cameras
        if self.record_cameras and shots is not None:
            info["cameras"] = {
                "names": [im["name"] for im in shots],
                "color": np.stack([im["color"] for im in shots]),
                "depth": np.stack([im["depth"] for im in shots]),
            }
        info.update(extra)
        return info

    # -- gymnasium API ------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._check_open()
        super().reset(seed=seed)
        if options:
            unknown = set(options) - {"task_options"}
            if unknown:
                raise ValueError(f"reset options: unknown key(s) {sorted(unknown)}; known: ['task_options']")
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        self.seed_used = int(seed)
        self._rng = np.random.default_rng(self.seed_used)
        self._oracle_rng = np.random.default_rng([self.seed_used, 1])
        task_options = {**self._task_options, **((options or {}).get("task_options") or {})}
        last_error = None
        for _ in range(self.max_reset_attempts):
            self.task = self._task_cls(mode=self.mode, **task_options)
            self.sim_steps = 0
            try:
                self._build_scene(self._rng)
            except SceneError as exc:
                last_error = exc
                continue
            break
        else:
            raise RuntimeError(
                f"{self.task_id}: could not build a scene in {self.max_reset_attempts} attempts (seed {seed}): {last_error}"
            )
        self.steps = 0
        self._failure = None
        settled = self.settle(min_steps=self.hz // 20)  # let freshly loaded objects drop into place
        obs = self._observe()
        return obs, self._info(settled=settled)

    def _parse_action(self, action) -> tuple:
        # A policy's Action (cliport.policy.Action) carries its own conversion to the action dict,
        # so env.step(policy.act(obs, goal)) works as written.
        if not isinstance(action, dict) and callable(getattr(action, "env_action", None)):
            action = action.env_action()
        if not isinstance(action, dict):
            raise ValueError(f"action must be a dict with keys 'pick' and 'place' (or a policy's Action), "
                             f"got {type(action).__name__}")
        missing = {"pick", "place"} - set(action)
        extra = set(action) - {"pick", "place"}
        if missing or extra:
            raise ValueError(f"action must have exactly the keys 'pick' and 'place' (missing {sorted(missing)}, extra {sorted(extra)})")
        poses = []
        for key in ("pick", "place"):
            try:
                value = np.asarray(action[key], dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"action[{key!r}] must be 4 numbers [x, y, z, yaw]: {exc}") from exc
            if value.shape != (4,):
                raise ValueError(f"action[{key!r}] must have shape (4,) = [x, y, z, yaw], got shape {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"action[{key!r}] has non-finite values: {value.tolist()}")
            poses.append(value)
        return poses[0], poses[1]

    def _outside(self, value) -> str | None:
        tol = 1e-5
        for axis, name in enumerate("xyz"):
            lo, hi = BOUNDS[axis]
            if not (lo - tol <= value[axis] <= hi + tol):
                return f"{name} = {value[axis]:.6g} is outside the workspace [{lo}, {hi}]"
        return None

    def step(self, action):
        self._check_open()
        if self.robot is None:
            raise RuntimeError("call reset() before step()")
        pick, place = self._parse_action(action)
        self.steps += 1
        failure = None
        for key, value in (("pick", pick), ("place", place)):
            why = self._outside(value)
            if why:
                failure = f"{key} {why}"
                break
        motion_failed = False
        if failure is None:
            pose0 = (pick[:3], np.array(quat_from_yaw(pick[3])))
            pose1 = (place[:3], np.array(quat_from_yaw(place[3])))
            primitive = PRIMITIVES[self.task.primitive](**self.task.primitive_options)
            result = primitive(self, pose0, pose1)
            if not result.ok:
                failure = result.reason
                motion_failed = True
                self.ee.release()
        settled = self.settle()
        if motion_failed:
            # As the original's timeout: a failed motion ends the episode with reward 0; the
            # task's reward is not computed (the scene may hold a half-finished motion).
            reward, reward_info = 0.0, {"step_reward": 0.0, "progress": self.task.progress}
        else:
            reward, reward_info = self.task.reward(self)
        terminated = bool(motion_failed or self.task.done())
        truncated = bool(not terminated and self.steps >= self.task.max_steps)
        obs = self._observe()
        extra = {"settled": settled, "reward": float(reward), **reward_info}
        if failure is not None:
            extra["failure"] = failure
        return obs, float(reward), terminated, truncated, self._info(**extra)

    def oracle_action(self) -> dict[str, np.ndarray] | None:
        """The task's expert action for the current state (same format as actions), or ``None``."""
        self._check_open()
        if self.robot is None:
            raise RuntimeError("call reset() before oracle_action()")
        poses = self.task.oracle(self, self._oracle_rng)
        if poses is None:
            return None
        act = pose_to_action(*poses)
        for key in ("pick", "place"):
            act[key][:3] = np.clip(act[key][:3], POSITION_LOW, POSITION_HIGH)
        return act

    def render(self):
        """RGB frame (480 x 640) of the front camera."""
        self._check_open()
        if self.render_mode is None:
            return None
        return self.observer.front_frame()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.robot = self.ee = None
        renderers.release(self.client, self.renderer, id(self))

    def _check_open(self):
        if self._closed:
            raise RuntimeError("the environment is closed")

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass
