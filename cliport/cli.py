"""The ``cliport`` command. Each sub-command lives in the module that owns its work and is
imported only when called, so ``cliport describe`` never pays for PyBullet and vice versa."""
from __future__ import annotations

import importlib
import os
import sys

from cliport.allocator import ENV_OPT_OUT, retain_freed_memory

# name -> ("module:function", one-line help). Each function takes argv (list[str]) and returns an exit code.
COMMANDS: dict[str, tuple[str, str]] = {
    "describe": ("cliport.describe:main", "print a preset's resolved spec and its parameter counts"),
    "presets": ("cliport.describe:presets_main", "list the shipped presets and registered components"),
    "tasks": ("cliport.envs.cli:main", "list the simulated tasks"),
    "demos": ("cliport.data.cli:demos_main", "generate oracle demonstrations (parallel, resumable)"),
    "data": ("cliport.data.cli:data_main", "inspect or verify a dataset folder"),
    "train": ("cliport.train:main", "train a policy from a preset"),
    "eval": ("cliport.evaluate:main", "evaluate checkpoints on stored val/test scenes"),
    "ablate": ("cliport.ablate:main", "run a table of experiments end to end"),
    "show": ("cliport.show:main", "draw affordance heatmaps or an episode video"),
    "quickstart": ("cliport.quickstart:main", "demos -> train -> eval -> table on CPU in minutes"),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: cliport COMMAND [ARGS]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"cliport: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    if os.environ.get(ENV_OPT_OUT, "1") != "0":
        retain_freed_memory()
    module_name, func_name = COMMANDS[name][0].split(":")
    func = getattr(importlib.import_module(module_name), func_name)
    return int(func(rest) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
