"""PyBullet simulation of the CLIPort tabletop tasks.

``make(task_id, mode="train", **options)`` builds a gymnasium environment (see
``CliportEnv``); ``list_tasks()`` lists the task ids; ``policy_input(obs)`` turns an
observation into the [6, 320, 160] float32 array the policies take.
"""
from __future__ import annotations

import numpy as np

from cliport import geometry
from cliport.io import quiet_simulator_import

quiet_simulator_import()  # pybullet's C code prints its build date on import

from . import assets
from .environment import CliportEnv, pixel_action, pose_to_action
from .renderers import DEFAULT_RENDERER, RENDERERS, default_renderer
from .task import ALL_COLORS, COLORS, EVAL_COLORS, TRAIN_COLORS, Goal, SceneError, Task, split_colors
from .tasks import get_task, list_tasks, register

__all__ = [
    "make", "policy_input", "list_tasks", "get_task", "register", "CliportEnv", "Task", "Goal", "SceneError",
    "assets", "pixel_action", "pose_to_action", "RENDERERS", "DEFAULT_RENDERER", "default_renderer", "COLORS", "TRAIN_COLORS", "EVAL_COLORS", "ALL_COLORS", "split_colors",
]


def make(task_id: str, mode: str = "train", **options) -> CliportEnv:
    """The environment of task ``task_id`` in ``mode`` ('train', 'val' or 'test'); ``options``
    go to ``CliportEnv`` (e.g. ``renderer="egl"`` for speed, ``record_cameras=True``, ``hz=240``,
    ``task_options={...}``)."""
    return CliportEnv(task_id, mode, **options)


def policy_input(obs: dict) -> np.ndarray:
    """``[6, 320, 160]`` float32 (channels first): color in 0..255 then the height (metres)
    three times (C.2); see :func:`cliport.geometry.policy_image`."""
    try:
        color, height = obs["color"], obs["height"]
    except (KeyError, TypeError) as exc:
        raise ValueError("observation must be a dict with 'color' and 'height'") from exc
    return geometry.policy_image(color, height)