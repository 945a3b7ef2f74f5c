"""The ``cliport train`` argument parser, in a module of its own that imports neither torch nor
the simulator: ``cliport train --help`` and argument errors answer at once, before
:mod:`cliport.train` (which imports torch) is loaded."""
from __future__ import annotations

import argparse

from cliport.cli_util import add_data_root, add_output, command_parser

__all__ = ["build_parser"]


def _key_value(text: str) -> str:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"{text!r}: expected key=value")
    return text


def build_parser() -> argparse.ArgumentParser:
    """The options of ``cliport train``; their destinations are the fields of
    :class:`cliport.train.TrainConfig` (``--low-memory`` sets three of them)."""
    p = command_parser(
        "cliport train", "Train a policy from a preset (resumable: run the same command again to continue).",
        ["cliport train --preset cliport --task put-block-in-bowl-seen-colors --demos 100 --steps 201000 "
         "--data data --out runs/cliport-pbib-n100"])
    p.add_argument("--preset", required=True, help="preset name or spec file")
    p.add_argument("--task", required=True, help="task or multi-task group")
    p.add_argument("--demos", type=int, required=True, metavar="N", help="number of training demonstrations")
    p.add_argument("--steps", type=int, required=True, help="training iterations")
    p.add_argument("--batch-size", type=int, default=1, help="batch per process (default 1, as the paper)")
    p.add_argument("--set", dest="overrides", action="append", type=_key_value, default=None, metavar="KEY=VALUE",
                   help="spec override (dotted key), repeatable")
    add_output(p, "run folder: checkpoints, losses, run.json", required=True)
    add_data_root(p, "the training demos (default: the run folder's parent's data/)", default=None, dest="data_dir")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=1e-4,
                   help="Adam's learning rate (default 1e-4, the paper's)")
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
    p.add_argument("--activation-checkpointing", nargs="?", const="streams", choices=["streams", "blocks", "nested"],
                   default=None, metavar="{streams,blocks,nested}",
                   help="recompute the streams' activations in the backward pass instead of keeping them: "
                        "less memory, the same numbers, slower (alone: one segment per stream; 'blocks': one "
                        "per residual/U-Net block; 'nested': both, the least memory)")
    p.add_argument("--adam-impl", choices=["for-loop", "foreach", "fused"], default=None,
                   help="Adam's implementation (same numbers; default: fused, the least memory)")
    p.add_argument("--optimizer-in-backward", action="store_true",
                   help="apply Adam to each parameter as soon as its gradient is ready and free it, so all "
                        "gradients never exist at once (not with --amp fp16 or several processes)")
    p.add_argument("--low-memory", action="store_true",
                   help="the least memory with the same numbers: --activation-checkpointing nested (unless "
                        "given), --optimizer-in-backward, and freed memory handed back to the OS at once "
                        "(cliport.allocator.return_freed_memory); slower")
    p.add_argument("--no-memory-check", dest="memory_check", action="store_false",
                   help="start even when the available memory looks too small for the run")
    p.add_argument("--log-every", type=int, default=1)
    p.add_argument("--no-progress", dest="progress", action="store_false")
    return p
