"""Every task variant as a gymnasium environment id: ``cliport/TASK-v0``.

::

    import gymnasium
    import cliport.gym  # registers the ids (or: gymnasium.make("cliport.gym:cliport/TASK-v0"))

    env = gymnasium.make("cliport/put-block-in-bowl-seen-colors-v0", mode="test", max_episode_steps=10)
    obs, info = env.reset(seed=10001)
    obs["instruction"]   # "put the red block in a green bowl." (also info["lang_goal"])

The observation is the simulator's ``{"color", "height"}`` heightmap pair plus ``instruction``
(a :class:`gymnasium.spaces.Text`), so language-conditioned agents need no side channel; it
changes during an episode for the ``-seq`` tasks. Keyword arguments of ``gymnasium.make`` go to
:class:`cliport.envs.CliportEnv` (``mode``, ``renderer``, ``task_options``, ...). Episodes end
(``truncated``) at the task's own step limit; ``max_episode_steps`` adds gymnasium's
``TimeLimit``. Actions are ``{"pick", "place"}``, each ``[x, y, z, yaw]`` scaled to ``[-1, 1]``
over the workspace and yaw range (gymnasium's convention; :meth:`CliportGymEnv.to_world` and
:meth:`CliportGymEnv.from_world` convert, and ``oracle_action()`` answers in the scaled form). ``render()`` returns the front camera's RGB frame, so ``RecordVideo`` works (it needs ``moviepy``, which the test extra installs).
:class:`InstructionObservation` adds the same key to an environment built with
:func:`cliport.envs.make`.
"""
from __future__ import annotations

import string

import gymnasium
import numpy as np
from gymnasium import spaces

from cliport.envs import CliportEnv, list_tasks
from cliport.envs.environment import ACTION_HIGH, ACTION_LOW

__all__ = ["NAMESPACE", "VERSION", "env_id", "register_all", "CliportGymEnv", "InstructionObservation",
           "INSTRUCTION_CHARSET", "INSTRUCTION_MAX_LENGTH"]

NAMESPACE = "cliport"
VERSION = 0
INSTRUCTION_CHARSET = string.ascii_letters + string.digits + string.punctuation + " "
INSTRUCTION_MAX_LENGTH = 512


def instruction_space() -> spaces.Text:
    return spaces.Text(max_length=INSTRUCTION_MAX_LENGTH, min_length=0, charset=INSTRUCTION_CHARSET)


def _with_instruction(obs: dict, instruction) -> dict:
    text = "" if instruction is None else str(instruction)
    return {**obs, "instruction": text}


class CliportGymEnv(CliportEnv):
    """:class:`CliportEnv` whose observation also carries the current instruction."""

    def __init__(self, task: str, mode: str = "train", **options):
        super().__init__(task, mode, **options)
        self.observation_space = spaces.Dict({**self.observation_space.spaces, "instruction": instruction_space()})
        unit = spaces.Box(-1.0, 1.0, ACTION_LOW.shape, dtype=np.float32)
        self.action_space = spaces.Dict({"pick": unit, "place": spaces.Box(-1.0, 1.0, ACTION_LOW.shape, dtype=np.float32)})

    @staticmethod
    def to_world(action: dict) -> dict:
        """Scaled ``[-1, 1]`` action -> the simulator's world poses ``[x, y, z, yaw]``."""
        half = (ACTION_HIGH.astype(np.float64) - ACTION_LOW) / 2
        return {k: (ACTION_LOW + (np.asarray(action[k], np.float64) + 1.0) * half).astype(np.float32)
                for k in ("pick", "place")}

    @staticmethod
    def from_world(action: dict) -> dict:
        """World poses -> the scaled action (inverse of :meth:`to_world`)."""
        half = (ACTION_HIGH.astype(np.float64) - ACTION_LOW) / 2
        return {k: ((np.asarray(action[k], np.float64) - ACTION_LOW) / half - 1.0).astype(np.float32)
                for k in ("pick", "place")}

    def oracle_action(self):
        act = super().oracle_action()
        return None if act is None else self.from_world(act)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = super().reset(seed=seed, options=options)
        return _with_instruction(obs, self.task.lang_goal), info

    def step(self, action):
        self._parse_action(action)  # the same clear errors for a malformed action
        obs, reward, terminated, truncated, info = super().step(self.to_world(action))
        return _with_instruction(obs, self.task.lang_goal), reward, terminated, truncated, info


class InstructionObservation(gymnasium.ObservationWrapper):
    """Adds ``instruction`` (the task's current language goal) to a :class:`CliportEnv`'s
    observation, for environments made with :func:`cliport.envs.make`."""

    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        if not isinstance(env.unwrapped, CliportEnv):
            raise TypeError(f"InstructionObservation wraps a CliportEnv, got {type(env.unwrapped).__name__}")
        self.observation_space = spaces.Dict({**env.observation_space.spaces, "instruction": instruction_space()})

    def observation(self, observation):
        return _with_instruction(observation, self.env.unwrapped.task.lang_goal)


def env_id(task: str) -> str:
    """The gymnasium id of a task variant: ``cliport/TASK-v0``."""
    return f"{NAMESPACE}/{task}-v{VERSION}"


def register_all() -> list[str]:
    """Register every task id of :func:`cliport.envs.list_tasks` (idempotent); returns the ids."""
    ids = []
    for task in list_tasks():
        name = env_id(task)
        if name not in gymnasium.registry:
            gymnasium.register(id=name, entry_point=CliportGymEnv, kwargs={"task": task},
                               disable_env_checker=False, order_enforce=True)
        ids.append(name)
    return ids


register_all()
