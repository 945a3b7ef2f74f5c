"""Task registry: kebab-case ids (as the original's) -> (Task subclass, constructor options).

Register a task by decorating its class, once per id::

    @register("put-block-in-bowl-seen-colors", colors="seen")
    @register("put-block-in-bowl-unseen-colors", colors="unseen")
    class PutBlockInBowl(Task): ...

Every module of this package is imported when the registry is first used, so a new task file
dropped here registers itself.
"""
from __future__ import annotations

import importlib
import pkgutil

from ..task import Task

_REGISTRY: dict[str, tuple[type[Task], dict]] = {}
_LOADED = False


def register(task_id: str, **options):
    """Class decorator registering ``task_id`` as the class built with ``options``."""

    def decorator(cls: type[Task]) -> type[Task]:
        if not (isinstance(cls, type) and issubclass(cls, Task)):
            raise TypeError(f"register({task_id!r}) must decorate a Task subclass, got {cls!r}")
        if task_id in _REGISTRY and _REGISTRY[task_id][0] is not cls:
            raise ValueError(f"task id {task_id!r} is already registered by {_REGISTRY[task_id][0].__name__}")
        _REGISTRY[task_id] = (cls, dict(options))
        return cls

    return decorator


def _load_all() -> None:
    global _LOADED
    if _LOADED:
        return
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")
    _LOADED = True


def list_tasks() -> list[str]:
    """Every registered task id, sorted."""
    _load_all()
    return sorted(_REGISTRY)


def get_task(task_id: str) -> tuple[type[Task], dict]:
    """(Task subclass, options) of ``task_id``."""
    _load_all()
    if task_id not in _REGISTRY:
        import difflib

        close = difflib.get_close_matches(task_id, list(_REGISTRY), n=3)
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise KeyError(f"unknown task {task_id!r}{hint} (see `cliport tasks`)")
    return _REGISTRY[task_id]


def make_task(task_id: str, mode: str = "train", **options) -> Task:
    cls, base = get_task(task_id)
    return cls(mode=mode, **{**base, **options})
