"""``import cliport.gym`` registers every task variant as a gymnasium id ``cliport/TASK-v0``
(and ``gymnasium.make("cliport.gym:cliport/TASK-v0")`` works). The code lives in
:mod:`cliport.envs.gym`, beside the environment it wraps; this module keeps the short name."""
from cliport.envs.gym import (  # noqa: F401  (re-exported; importing registers the ids)
    INSTRUCTION_CHARSET,
    INSTRUCTION_MAX_LENGTH,
    NAMESPACE,
    VERSION,
    CliportGymEnv,
    InstructionObservation,
    __all__,
    env_id,
    register_all,
)
