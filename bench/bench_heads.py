"""Benchmark the place head's pieces: correlation formulations (forward, backward) and the
rotated crops, at the paper's sizes (36 kernels of 3x64x64 over a 3x384x224 key per sample).

Prints one JSON line per configuration. ``conv2d`` (the original's ``F.conv2d``) is included only
with ``--with-conv2d``: its backward is pathologically slow on some CPUs (minutes).

    python bench/bench_heads.py --batch 1 8 --repeats 3
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from cliport.heads.correlation import correlate
from cliport.heads.rotation import rotated_crops, rotation_angles


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_correlation(method, batch, args, device):
    g = torch.Generator().manual_seed(0)
    pad = args.crop // 2
    key = torch.randn(batch, args.channels, args.height + 2 * pad, args.width + 2 * pad, generator=g).to(device)
    kernels = torch.randn(batch * args.rotations, args.channels, args.crop, args.crop, generator=g).to(device)
    key.requires_grad_(True)
    kernels.requires_grad_(True)
    fwd, bwd = [], []
    for it in range(args.warmup + args.repeats):
        key.grad = kernels.grad = None
        _sync(device)
        t0 = time.perf_counter()
        out = correlate(key, kernels, (args.height, args.width), method=method)
        _sync(device)
        t1 = time.perf_counter()
        out.backward(torch.ones_like(out))
        _sync(device)
        t2 = time.perf_counter()
        if it >= args.warmup:
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
    return {"forward_s": statistics.median(fwd), "backward_s": statistics.median(bwd),
            "iteration_s": statistics.median(f + b for f, b in zip(fwd, bwd))}


def bench_crops(batch, args, device):
    g = torch.Generator().manual_seed(0)
    image = (torch.rand(batch, 6, args.height, args.width, generator=g) * 255).to(device)
    pivot = torch.stack([torch.randint(0, args.height, (batch,), generator=g),
                         torch.randint(0, args.width, (batch,), generator=g)], 1).to(device)
    angles = rotation_angles(args.rotations, device=device)
    times = []
    for it in range(args.warmup + args.repeats):
        _sync(device)
        t0 = time.perf_counter()
        padded = torch.nn.functional.pad(image, (args.crop // 2,) * 4)
        crops = rotated_crops(image, pivot, angles, args.crop)
        _sync(device)
        if it >= args.warmup:
            times.append(time.perf_counter() - t0)
    assert crops.shape == (batch * args.rotations, 6, args.crop, args.crop) and padded.shape[0] == batch
    return {"pad_and_crops_s": statistics.median(times)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--methods", nargs="+", default=["direct", "fft"], choices=["direct", "fft", "conv2d"])
    parser.add_argument("--with-conv2d", action="store_true", help="also time plain F.conv2d (slow on CPU)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--height", type=int, default=320)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--crop", type=int, default=64)
    parser.add_argument("--channels", type=int, default=3)
    parser.add_argument("--rotations", type=int, default=36)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    methods = list(args.methods) + (["conv2d"] if args.with_conv2d and "conv2d" not in args.methods else [])
    base = {"bench": "heads", "device": str(device), "threads": torch.get_num_threads(), "torch": torch.__version__,
            "rotations": args.rotations, "crop": args.crop, "key": [args.channels, args.height + args.crop,
                                                                    args.width + args.crop]}
    try:
        base["load_avg_1min"] = os.getloadavg()[0]
    except OSError:  # pragma: no cover - not on every platform
        pass
    for batch in args.batch:
        print(json.dumps({**base, "what": "pad_and_crops", "batch": batch, **bench_crops(batch, args, device)}),
              flush=True)
        for method in methods:
            result = bench_correlation(method, batch, args, device)
            print(json.dumps({**base, "what": "correlation", "method": method, "batch": batch, **result}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
