"""The ``cliport train`` argument parser, in a module of its own that imports neither torch nor
the simulator: ``cliport train --help`` and argument errors answer at once, before
:mod:`cliport.train` (which imports torch) is loaded."""
from __future__ import annotations

import argparse

__all__ = ["build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cliport train", description="Train a policy from a preset.")
    p.add_argument("--preset", required=True, help="preset name or spec file")
    p.add_argument("--task", required=True, help="task or multi-task group")
    p.add_argument("--demos", type=int, required=True, help="number of training demonstrations")
    p.add_argument("--steps", type=int, required=True, help="training iterations")
    p.add_argument("--batch-size", type=int, default=1, help="batch per process (default 1, as the paper)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="spec override (dotted key), repeatable")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--data", default=None, help="dataset root (default: RUN/../data)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-steps", type=int, nargs="+", default=None,
                   help="checkpoint steps (default: the paper's, truncated to --steps)")
    p.add_argument("--keep-optimizer", choices=["last", "all"], default="last",
                   help="which checkpoints keep the optimizer state (2/3 of a checkpoint's size): only "
                        "the newest, which resuming needs (default), or every one")
    p.add_argument("--amp", choices=["bf16", "fp16", "none"], default=None)
    p.add_argument("--workers", type=int, default=0, help="data-loading worker processes")
    p.add_argument("--resume-every", type=int, default=1000,
                   help="steps between rolling resume checkpoints (0: off)")
    p.add_argument("--device", default=None)
    p.add_argument("--channels-last", action="store_true",
                   help="convolution weights in channels-last memory format (faster on some CPUs and GPUs)")
    p.add_argument("--no-memory-check", action="store_true",
                   help="start even when the available memory looks too small for the run")
    p.add_argument("--log-every", type=int, default=1)
    p.add_argument("--no-progress", action="store_true")
    return p
