"""Training and inference speed, peak memory and the compute floor of each preset.

Prints one JSON line per configuration. Each configuration runs in a fresh subprocess so that
its peak resident memory is its own. Random weights (no downloads).

    python bench/bench_model.py                                  # cliport and transporter, B = 1, 4, 8
    python bench/bench_model.py --presets cliport --batch 1 --dtype bf16 --channels-last
    python bench/bench_model.py --presets all --batch 1 --iters 3
    python bench/bench_model.py --presets cliport --batch 1 --modes train --activation-checkpointing blocks \
        --adam-impl fused --optimizer-in-backward                # the training-memory switches
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import torch

from _machine import device_name

from cliport import memory

H, W = 320, 160


def matmul_throughput(device: torch.device, dtype: torch.dtype, n: int = 2048, reps: int = 10) -> float:
    """Measured dense matmul FLOP/s on this device and dtype (the compute floor's denominator)."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    for _ in range(3):
        a @ b
    sync(device)
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    sync(device)
    return 2 * n**3 * reps / (time.perf_counter() - start)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def make_batch(goal_kind: str, batch_size: int, device: torch.device, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    image = torch.cat([torch.rand(batch_size, 3, H, W, generator=g) * 255,
                       (torch.rand(batch_size, 1, H, W, generator=g) * 0.1).expand(-1, 3, -1, -1)], 1)
    batch = {
        "image": image.to(device),
        "pick": torch.randint(40, 120, (batch_size, 2), generator=g).to(device),
        "pick_theta": torch.zeros(batch_size, device=device),
        "place": torch.randint(40, 120, (batch_size, 2), generator=g).to(device),
        "place_theta": (torch.rand(batch_size, generator=g) * 6.28).to(device),
    }
    if goal_kind == "language":
        batch["goal"] = [f"put the red block number {i} in a blue bowl" for i in range(batch_size)]
    elif goal_kind == "image":
        batch["goal"] = batch["image"].flip(-1).contiguous()
    return batch


def peak_memory_bytes(device: torch.device) -> int:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB


def run_one(args) -> dict:
    import cliport
    from cliport.specs import load_spec, without_pretrained

    if args.retain_freed_memory:
        from cliport.allocator import retain_freed_memory

        retain_freed_memory()
    if args.return_freed_memory:
        from cliport.allocator import return_freed_memory

        return_freed_memory()
    torch.manual_seed(0)
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[args.dtype]
    overrides = list(args.set or [])
    policy = cliport.create_policy(without_pretrained(load_spec(args.preset, overrides))).to(device)
    if args.channels_last:
        policy = policy.to(memory_format=torch.channels_last)
    if args.activation_checkpointing and args.mode == "train":
        memory.apply_activation_checkpointing(policy, args.activation_checkpointing)
    params = policy.trainable_parameters()
    if args.adam_impl == "default":  # torch's choice: for-loop on CPU, foreach on CUDA
        optimizer = torch.optim.Adam(params, lr=1e-4)
    elif args.optimizer_in_backward:
        optimizer = memory.OptimizerInBackward(params, 1e-4, args.adam_impl)
    else:
        optimizer = memory.make_adam(params, 1e-4, args.adam_impl)
    batch = make_batch(policy.goal_kind, args.batch, device)
    goal = batch.get("goal")
    build_memory = peak_memory_bytes(device)  # libraries, weights and the batch, before any pass

    def autocast():
        if dtype is None:
            return torch.autocast(device.type, enabled=False)
        return torch.autocast(device.type, dtype=dtype)

    def timed(fn):
        sync(device)
        start = time.perf_counter()
        out = fn()
        sync(device)
        return out, time.perf_counter() - start

    result = {
        "bench": "model", "mode": args.mode, "preset": args.preset, "batch": args.batch, "dtype": args.dtype,
        "channels_last": args.channels_last, "threads": torch.get_num_threads(), "device": device_name(device),
        "torch": torch.__version__, "cliport": cliport.__version__, "overrides": overrides,
        "retain_freed_memory": args.retain_freed_memory, "return_freed_memory": args.return_freed_memory,
        "activation_checkpointing": args.activation_checkpointing, "adam_impl": args.adam_impl,
        "optimizer_in_backward": args.optimizer_in_backward, "joint_backward": args.joint_backward,
        "peak_memory_after_build_bytes": build_memory,
        "malloc_env": {k: v for k, v in os.environ.items() if k.startswith("MALLOC_")},
    }
    def train_pass():
        with autocast():
            loss = policy.loss(batch)["total"]
        loss.backward()

    if args.mode == "train":
        one_pass = train_pass
        policy.train()
        split = {"pick_fwd": [], "pick_bwd": [], "place_fwd": [], "place_bwd": [], "step": [], "iter": []}
        losses = []
        for it in range(args.warmup + args.iters):
            start = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            if args.joint_backward:
                # As cliport.train does: both heads' losses in one graph, one backward (the
                # activations of both heads are kept together); the split is forward / backward.
                with autocast():
                    out, t_pf = timed(lambda: policy(batch))
                pick_loss, place_loss, t_qf = out["pick"], out["place"], 0.0
                _, t_pb = timed(out["total"].float().backward)
                t_qb = 0.0
            else:
                with autocast():
                    pick_loss, t_pf = timed(lambda: policy.pick.loss(batch["image"], goal, batch["pick"],
                                                                     batch["pick_theta"]))
                _, t_pb = timed(pick_loss.backward)
                with autocast():
                    place_loss, t_qf = timed(lambda: policy.place.loss(batch["image"], goal, batch["place"],
                                                                       batch["place_theta"], pivot=batch["pick"]))
                _, t_qb = timed(place_loss.backward)
            _, t_s = timed(lambda: optimizer.step())
            if args.zero_grad_after_step:
                optimizer.zero_grad(set_to_none=True)
            total = time.perf_counter() - start
            losses.append(float(pick_loss) + float(place_loss))
            if it >= args.warmup:
                for key, value in zip(split, (t_pf, t_pb, t_qf, t_qb, t_s, total)):
                    split[key].append(value)
        med = {k: statistics.median(v) for k, v in split.items()}
        result.update({
            "seconds_per_iter": med["iter"], "iters_per_second": 1 / med["iter"],
            "samples_per_second": args.batch / med["iter"],
            "split_seconds": {k: round(v, 4) for k, v in med.items() if k != "iter"},
            "losses": [round(x, 6) for x in losses],
        })
        result["peak_memory_bytes"] = peak_memory_bytes(device)  # before the FLOP count's extra pass
        if args.floor:
            from torch.utils.flop_counter import FlopCounterMode

            optimizer.zero_grad(set_to_none=True)
            with FlopCounterMode(display=False) as counter:
                one_pass()
            flops = counter.get_total_flops()
            mm = matmul_throughput(device, dtype or torch.float32)
            result.update({"flops_per_iter": flops, "matmul_flops_per_second": mm,
                           "floor_seconds": flops / mm, "multiple_of_floor": med["iter"] / (flops / mm)})
    else:
        policy.eval()
        obs = batch["image"]
        lat = []
        single_goal = goal[0] if isinstance(goal, list) or torch.is_tensor(goal) else None

        def act():
            return policy.act(obs, goal) if args.batch > 1 else policy.act(obs[0], single_goal)

        def one_pass():
            with autocast():
                act()

        for it in range(args.warmup + args.iters):
            with autocast():
                _, t = timed(act)
            if it >= args.warmup:
                lat.append(t)
        med = statistics.median(lat)
        result.update({"seconds_per_act": med, "acts_per_second": args.batch / med})
        result["peak_memory_bytes"] = peak_memory_bytes(device)
        if args.floor:
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False) as counter:
                one_pass()
            flops = counter.get_total_flops()
            mm = matmul_throughput(device, dtype or torch.float32)
            result.update({"flops_per_act": flops, "matmul_flops_per_second": mm,
                           "floor_seconds": flops / mm, "multiple_of_floor": med / (flops / mm)})
    if args.profile:
        result["profile_top_ops"] = profile_ops(args.profile, device, one_pass)
    return result


def profile_ops(top: int, device: torch.device, fn) -> list[dict]:
    """The ``top`` operators by self time over one call of ``fn`` (torch.profiler)."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        fn()
        sync(device)
    key = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
    events = sorted(prof.key_averages(), key=lambda e: getattr(e, key), reverse=True)[:top]
    total = sum(getattr(e, key) for e in prof.key_averages()) or 1.0
    return [{"op": e.key, "self_s": round(getattr(e, key) / 1e6, 4), "share": round(getattr(e, key) / total, 4),
             "calls": e.count} for e in events]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["cliport", "transporter"])
    parser.add_argument("--batch", nargs="+", type=int, default=[1, 4, 8])
    parser.add_argument("--modes", nargs="+", default=["train", "act"], choices=["train", "act"])
    parser.add_argument("--dtype", default="fp32", choices=["fp32", "bf16", "fp16"])
    parser.add_argument("--channels-last", action="store_true")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--floor", action="store_true", help="also count the FLOPs of an iteration (or an act) and compare with matmul speed")
    parser.add_argument("--set", action="append", help="dotted spec override (repeatable)")
    parser.add_argument("--retain-freed-memory", action="store_true",
                        help="as the cliport command does: glibc keeps freed blocks (cliport.allocator)")
    parser.add_argument("--return-freed-memory", action="store_true",
                        help="as cliport train --low-memory does: glibc hands large freed blocks back at once")
    parser.add_argument("--activation-checkpointing", choices=list(memory.CHECKPOINT_LEVELS), default=None,
                        help="train with the streams, their blocks, or both (nested) checkpointed (cliport.memory)")
    parser.add_argument("--adam-impl", choices=["default", *memory.ADAM_IMPLS], default="default",
                        help="Adam's implementation; default: torch's own choice (for-loop on CPU)")
    parser.add_argument("--optimizer-in-backward", action="store_true",
                        help="Adam applied per parameter inside the backward pass (needs --adam-impl other than default)")
    parser.add_argument("--joint-backward", action="store_true",
                        help="one backward of the total loss, as cliport.train does (default: one per head)")
    parser.add_argument("--zero-grad-after-step", action="store_true",
                        help="free the gradients right after the step, as cliport.train does")
    parser.add_argument("--profile", type=int, default=0, metavar="K",
                        help="also profile one more pass and report the K operators with the most self time")
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--preset", help=argparse.SUPPRESS)
    parser.add_argument("--mode", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.optimizer_in_backward and args.adam_impl == "default":
        parser.error("--optimizer-in-backward needs --adam-impl for-loop, foreach or fused")
    if args.one:
        args.batch = args.batch[0]
        print(json.dumps(run_one(args)), flush=True)
        return
    if args.presets == ["all"]:
        import cliport

        args.presets = cliport.list_presets()
    for preset in args.presets:
        for mode in args.modes:
            for batch in args.batch:
                cmd = [sys.executable, __file__, "--one", "--preset", preset, "--mode", mode, "--batch", str(batch),
                       "--dtype", args.dtype, "--device", args.device, "--threads", str(args.threads),
                       "--warmup", str(args.warmup), "--iters", str(args.iters)]
                cmd += ["--channels-last"] * args.channels_last + ["--floor"] * args.floor
                cmd += ["--profile", str(args.profile)] if args.profile else []
                cmd += ["--retain-freed-memory"] * args.retain_freed_memory + ["--return-freed-memory"] * args.return_freed_memory
                cmd += ["--activation-checkpointing", args.activation_checkpointing] if args.activation_checkpointing else []
                cmd += ["--adam-impl", args.adam_impl] + ["--optimizer-in-backward"] * args.optimizer_in_backward
                cmd += ["--joint-backward"] * args.joint_backward + ["--zero-grad-after-step"] * args.zero_grad_after_step
                for item in args.set or []:
                    cmd += ["--set", item]
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    print(json.dumps({"bench": "model", "preset": preset, "mode": mode, "batch": batch,
                                      "error": proc.stderr.strip().splitlines()[-1:]}), flush=True)
                else:
                    print(proc.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
