"""Demo generation and dataset loading figures, printed as JSON lines.

    python bench/bench_data.py                      # both parts, real simulator
    python bench/bench_data.py --part load --data DIR/put-block-in-bowl-seen-colors-train

``gen``: episodes per minute with 1 and 2 workers for each task (a fresh folder per run, worker
start-up and env construction included), bytes per stored step against the original's
6.45 MB. ``load``: samples per second collated into batches, with and without SE(2)
augmentation, cold (cache off) and warm (cache on), with 0 and 2 DataLoader workers.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ORIGINAL_BYTES_PER_STEP = 6.45e6
_OUT = sys.stdout


def _quiet_native_stdout() -> None:
    """Send what native code (PyBullet, EGL) prints on fd 1 to stderr, so stdout holds only the
    JSON lines; spawned workers inherit the redirection."""
    global _OUT
    sys.stdout.flush()
    _OUT = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)


def emit(**record) -> None:
    print(json.dumps(record), file=_OUT, flush=True)


def bench_generation(tasks: list[str], n: int, workers_list: list[int], root: Path) -> list[Path]:
    from cliport.data.demos import generate
    from cliport.data.manifest import dataset_info

    folders = []
    for task in tasks:
        for workers in workers_list:
            out = root / f"gen-w{workers}"
            t0 = time.perf_counter()
            rep = generate(task, "train", n, out, workers=workers, progress=False)
            wall = time.perf_counter() - t0
            info = dataset_info(rep.path)
            emit(bench="demos", task=task, workers=workers, episodes=rep.n_episodes, attempts=rep.n_attempts,
                 failures=rep.n_failures, seconds=round(wall, 2),
                 episodes_per_minute=round(60.0 * rep.n_episodes / wall, 2),
                 steps=info["n_steps"], bytes_per_step=round(info["bytes_per_step"]),
                 reduction_vs_original=round(ORIGINAL_BYTES_PER_STEP / max(info["bytes_per_step"], 1), 1),
                 renderer=info["renderer"], cpu_count=os.cpu_count())
            if workers == workers_list[0]:
                folders.append(rep.path)
    return folders


def bench_loading(folder: Path, batch_size: int, batches: int) -> None:
    import torch

    from cliport.data.dataset import DemoDataset, make_loader

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    for augment in (False, True):
        for cache_bytes, workers in ((0, 0), (2 << 30, 0), (2 << 30, 2)):
            ds = DemoDataset(folder, augment=augment, length=batch_size * (batches + 1), cache_bytes=cache_bytes)
            loader = make_loader(ds, batch_size, num_workers=workers)
            it = iter(loader)
            next(it)  # worker start-up and first decode out of the figure
            t0 = time.perf_counter()
            count = 0
            for batch in it:
                count += batch["image"].shape[0]
            wall = time.perf_counter() - t0
            emit(bench="load", folder=folder.name, augment=augment, cache=cache_bytes > 0, workers=workers,
                 batch_size=batch_size, samples=count, samples_per_second=round(count / wall, 1))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--part", choices=("all", "gen", "load"), default="all")
    p.add_argument("--tasks", nargs="+", default=["put-block-in-bowl-seen-colors", "stack-block-pyramid-seq-seen-colors"])
    p.add_argument("--n", type=int, default=4, help="episodes per generation run")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--data", type=Path, help="dataset folder for --part load (default: the first generated)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--batches", type=int, default=10)
    p.add_argument("--keep", type=Path, help="keep generated data here instead of a temporary folder")
    args = p.parse_args(argv)
    _quiet_native_stdout()

    root = args.keep or Path(tempfile.mkdtemp(prefix="cliport-bench-data-"))
    try:
        folders = []
        if args.part in ("all", "gen"):
            folders = bench_generation(args.tasks, args.n, args.workers, root)
        if args.part in ("all", "load"):
            folder = args.data or (folders[0] if folders else None)
            if folder is None:
                p.error("--part load needs --data")
            bench_loading(folder, args.batch_size, args.batches)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
