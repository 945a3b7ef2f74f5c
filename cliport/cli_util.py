"""What the ``cliport`` commands' argument parsers share: one meaning per flag, an example at the
end of every ``--help``, and old flag spellings that keep working for one release.

The flags that mean the same in every command (:data:`FLAG_CONVENTIONS`):

* ``--data ROOT``: a data root, the folder holding dataset folders ``<task>-<split>/``. The
  commands that make datasets (``cliport demos``, ``cliport convert original-dataset``) write
  into it; the others read from it.
* ``--out PATH``: the one thing a command creates that is not a data root: a run folder, an
  output folder or a file.
* ``--demos N``: number of training demonstrations (``train``, ``quickstart``; ``ablate``: the
  demo counts to run now).
* ``--episodes N``: number of episodes to generate or evaluate (``demos``, ``eval``,
  ``quickstart``).

Only the standard library is imported here, so building a parser stays cheap.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import textwrap
from collections.abc import Sequence

__all__ = ["CommandParser", "FLAG_CONVENTIONS", "command_parser", "add_subcommand", "example_epilog",
           "add_data_root", "add_output"]

#: The shared flags, as ``cliport --help`` lists them.
FLAG_CONVENTIONS = """\
flags that mean the same in every command that takes them:
  --data ROOT    a data root, holding dataset folders <task>-<split>/ (demos writes into it, the others read it)
  --out PATH     what the command creates other than a data root: a run folder, an output folder or a file
  --demos N      number of training demonstrations (train, quickstart; ablate: the demo counts to run now)
  --episodes N   number of episodes to generate or evaluate (demos, eval, quickstart)"""


class CommandParser(argparse.ArgumentParser):
    """An :class:`argparse.ArgumentParser` that also accepts deprecated flag spellings
    (:meth:`deprecate`): each is replaced by its new flag before parsing, with a warning on
    stderr. The old spelling is no option of the parser, so ``--help`` shows only the new one
    and a required new flag stays required (given either way)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.deprecated: dict[str, str] = {}

    def deprecate(self, old: str, new: str) -> None:
        """Accept ``old`` (e.g. ``--n``) as a spelling of the existing option ``new`` for one
        more release."""
        if new not in self._option_string_actions:
            raise ValueError(f"{self.prog}: cannot deprecate {old} in favour of {new}: {new} is not an option")
        if old in self._option_string_actions:
            raise ValueError(f"{self.prog}: cannot deprecate {old}: it is still an option of its own")
        self.deprecated[old] = new

    def _renamed(self, args: list[str]) -> list[str]:
        out = []
        for i, arg in enumerate(args):
            if arg == "--":  # everything after it is positional
                return out + args[i:]
            old, sep, value = arg.partition("=")
            new = self.deprecated.get(old)
            if new is not None:
                print(f"{self.prog}: warning: {old} is deprecated and will be removed in the next release; "
                      f"use {new}", file=sys.stderr)
                arg = new + sep + value
            out.append(arg)
        return out

    def parse_known_args(self, args: Sequence[str] | None = None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(self._renamed(args) if self.deprecated else args, namespace)


def example_epilog(*examples: str) -> str:
    """The ``Example:`` block that ends a command's ``--help``: one full command line each."""
    if not examples:
        raise ValueError("example_epilog needs at least one example command line")
    return ("Example:" if len(examples) == 1 else "Examples:") + "\n" + "\n".join(f"  {e}" for e in examples)


def _fill(text: str | None) -> str | None:
    """Wrap each paragraph of a description to the terminal, as argparse would: the raw
    formatter (which keeps the example's lines) does not wrap it."""
    if not text:
        return text
    width = max(shutil.get_terminal_size().columns - 2, 40)
    paragraphs = textwrap.dedent(text).strip().split("\n\n")
    return "\n\n".join(textwrap.fill(" ".join(p.split()), width) for p in paragraphs)


def command_parser(prog: str, description: str, examples: Sequence[str], **kwargs) -> CommandParser:
    """The parser of a ``cliport`` command: ``examples`` (full command lines, each one that works)
    end its ``--help``."""
    return CommandParser(prog=prog, description=_fill(description), epilog=example_epilog(*examples),
                         formatter_class=argparse.RawDescriptionHelpFormatter, **kwargs)


def add_subcommand(subparsers, name: str, help: str, examples: Sequence[str],
                   description: str | None = None) -> CommandParser:
    """A sub-command (``cliport data verify``) with its own example."""
    return subparsers.add_parser(name, help=help, description=_fill(description or help),
                                 epilog=example_epilog(*examples),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)


def add_data_root(parser: argparse.ArgumentParser, purpose: str, **kwargs) -> argparse.Action:
    """``--data ROOT``: a data root (dataset folders ``<task>-<split>/`` inside)."""
    return parser.add_argument("--data", metavar="ROOT", help=f"data root (folders <task>-<split>/ inside): {purpose}",
                               **kwargs)


def add_output(parser: argparse.ArgumentParser, what: str, metavar: str = "DIR", **kwargs) -> argparse.Action:
    """``--out PATH``: what the command creates (a run folder, an output folder or a file), never a
    data root (that is ``--data``)."""
    if "data root" in what or "dataset" in what:
        raise ValueError(f"--out {what!r}: --out never names a data root; use add_data_root (--data)")
    return parser.add_argument("--out", metavar=metavar, help=what, **kwargs)
