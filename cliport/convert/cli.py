"""``cliport convert SOURCE-KIND ...``: each kind lives in its own module."""
from __future__ import annotations

import importlib
import sys

from cliport.cli_util import example_epilog

KINDS = {
    "original-checkpoint": ("cliport.convert.checkpoint:main", "a released CLIPort .ckpt -> a run folder"),
    "original-dataset": ("cliport.convert.dataset:main", "an original CLIPort dataset folder (or data root) -> dataset folders"),
}

EPILOG = example_epilog(
    "cliport convert original-checkpoint steps=400000.ckpt --out runs/released-cliport --data data",
    "cliport convert original-dataset original_data --data data --workers 4",
)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help") or argv[0] not in KINDS:
        lines = ["usage: cliport convert KIND ARGS", "", "kinds:"]
        lines += [f"  {k:<20} {h}" for k, (_, h) in KINDS.items()]
        lines += ["", "`cliport convert KIND --help`: the kind's flags and an example.", "", EPILOG]
        ok = bool(argv) and argv[0] in ("-h", "--help", "help")
        print("\n".join(lines), file=sys.stdout if ok else sys.stderr)
        return 0 if ok else 2
    module, func = KINDS[argv[0]][0].split(":")
    return int(getattr(importlib.import_module(module), func)(argv[1:]) or 0)
