"""The ``cliport`` command. Each sub-command lives in the module that owns its work and is
imported only when called, so ``cliport describe`` never pays for PyBullet and vice versa."""
from __future__ import annotations

import importlib
import os
import sys

from cliport.allocator import ENV_OPT_OUT, retain_freed_memory
from cliport.cli_util import FLAG_CONVENTIONS, example_epilog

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
    "convert": ("cliport.convert.cli:main", "convert a released CLIPort checkpoint or an original-code dataset"),
}

# name -> "module:function" returning the command's argparse parser, from a module that does not
# import torch: the arguments (and --help) are handled before the command's module is loaded.
PARSERS: dict[str, str] = {
    "train": "cliport.train_args:build_parser",
}


class _DropRandomInitNotice:
    """open_clip warns "Model initialized randomly" each time a CLIP model is built without
    weights; in a spec that is ``weights: null``, asked for on purpose, so the command drops it."""

    def filter(self, record) -> bool:
        return "initialized randomly" not in record.getMessage()


#: The workflow in four commands, at the end of ``cliport --help``.
EPILOG = example_epilog(
    "cliport demos --task put-block-in-bowl-seen-colors --split train --episodes 10 --data data",
    "cliport demos --task put-block-in-bowl-seen-colors --split val --episodes 20 --data data",
    "cliport train --preset cliport --task put-block-in-bowl-seen-colors --demos 10 --steps 1000 --data data "
    "--out runs/pbib-n10",
    "cliport eval --run runs/pbib-n10 --task put-block-in-bowl-seen-colors --split val --episodes 20",
)

#: Commands that run the simulator: PyBullet is imported up front with its banner silenced.
SIMULATOR_COMMANDS = frozenset({"tasks", "demos", "eval", "ablate", "show", "quickstart"})


def _quiet_known_notices(name: str = "") -> None:
    import logging

    if name in SIMULATOR_COMMANDS:
        from cliport.data.demos import quiet_simulator_import

        quiet_simulator_import()

    logger = logging.getLogger("open_clip.factory")
    if not any(isinstance(f, _DropRandomInitNotice) for f in logger.filters):
        logger.addFilter(_DropRandomInitNotice())


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: cliport COMMAND [ARGS]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", FLAG_CONVENTIONS, "", "`cliport COMMAND --help`: the command's flags and an example.", "",
              EPILOG]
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
    if name in PARSERS:
        parser_module, parser_func = PARSERS[name].split(":")
        getattr(importlib.import_module(parser_module), parser_func)().parse_args(rest)  # exits on --help or bad input
    if os.environ.get(ENV_OPT_OUT, "1") != "0":
        retain_freed_memory()
    _quiet_known_notices(name)
    module_name, func_name = COMMANDS[name][0].split(":")
    func = getattr(importlib.import_module(module_name), func_name)
    return int(func(rest) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
