"""Mixed precision against fp32: the same training run (same preset, data, seed and sampled
batches) once in fp32 and once under autocast, compared step by step.

Prints one JSON line per precision (seconds per iteration, losses) and one comparison line: the
largest and mean relative difference of the total loss over the steps, and of the pick and place
losses, so a tolerance can be read off. Demos are generated into ``--data`` if missing.

    python bench/bench_amp.py --preset transporter --steps 50 --set place.n_rotations=4
    python bench/bench_amp.py --preset cliport --steps 50 --amp bf16 --device cuda
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from _machine import device_name


def run(args, amp: str | None, data: Path, out: Path) -> dict:
    from cliport.train import train

    start = time.perf_counter()
    res = train(args.preset, args.task, args.demos, args.steps, out, batch_size=args.batch, overrides=args.set or None,
                data_dir=data, seed=args.seed, save_steps=[], amp=amp, device=args.device, progress=False,
                resume_every=None, channels_last=args.channels_last)
    wall = time.perf_counter() - start
    return {"amp": amp or "fp32", "seconds_per_iteration": wall / args.steps,
            "losses": [{k: r[k] for k in ("pick", "place", "total")} for r in res.losses]}


def relative(a: list[float], b: list[float]) -> dict:
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    rel = np.abs(x - y) / np.maximum(np.abs(x), 1e-12)
    return {"max_rel": float(rel.max()), "mean_rel": float(rel.mean()), "last10_mean_fp32": float(x[-10:].mean()),
            "last10_mean_amp": float(y[-10:].mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="transporter")
    parser.add_argument("--task", default="put-block-in-bowl-seen-colors")
    parser.add_argument("--demos", type=int, default=4)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--amp", default="bf16", choices=["bf16", "fp16"])
    parser.add_argument("--set", action="append", help="dotted spec override (repeatable)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, help="dataset root (default: a temporary folder)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--channels-last", action="store_true")
    args = parser.parse_args()
    from cliport.allocator import retain_freed_memory

    retain_freed_memory()  # as the cliport command does
    if args.threads:
        torch.set_num_threads(args.threads)

    import cliport
    import cliport.train  # noqa: F401  before the simulator: its import must precede PyBullet's EGL plugin
    from cliport.data.demos import generate

    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or Path(tmp) / "data"
        generate(args.task, "train", args.demos, data, progress=False)
        config = {"bench": "amp", "preset": args.preset, "task": args.task, "steps": args.steps, "batch": args.batch,
                  "set": args.set or [], "channels_last": args.channels_last, "device": device_name(args.device), "threads": torch.get_num_threads(),
                  "torch": torch.__version__, "cliport": cliport.__version__}
        runs = [run(args, None, data, Path(tmp) / "fp32"), run(args, args.amp, data, Path(tmp) / args.amp)]
    for r in runs:
        print(json.dumps({**config, **r}), flush=True)
    cmp = {part: relative([s[part] for s in runs[0]["losses"]], [s[part] for s in runs[1]["losses"]])
           for part in ("pick", "place", "total")}
    print(json.dumps({**config, "compare": f"fp32 vs {args.amp}", **cmp,
                      "speedup": runs[0]["seconds_per_iteration"] / runs[1]["seconds_per_iteration"]}), flush=True)


if __name__ == "__main__":
    main()
