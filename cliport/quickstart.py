"""``cliport quickstart``: the whole workflow in minutes on a CPU.

demos -> train ``cliport`` and ``transporter`` -> validate every checkpoint -> test the best ->
print a small table and save an affordance picture. The encoders are randomly initialised
(pretrained weights cannot be fetched offline), so the numbers show the pipeline working, not
the paper's results.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

__all__ = ["main", "QUICKSTART_OVERRIDES"]

TASK = "put-block-in-bowl-seen-colors"

#: Per preset: random-init encoders (no downloads); with 12 place rotations (below) the default
#: 12 iterations of both methods, their evaluation and the picture take about 6.5 minutes on two
#: CPU cores.
QUICKSTART_OVERRIDES = {
    "cliport": ["streams.semantic.vision.weights=null", "streams.semantic.text.weights=null"],
    "transporter": [],
}
COMMON_OVERRIDES = ["place.n_rotations=12"]


def _print_table(rows: list[dict]) -> str:
    head = f"| {'method':<12} | {'train steps':>11} | {'best val step':>13} | {'val score':>9} | {'test score':>10} |"
    sep = "|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|"
    lines = [head, sep]
    for r in rows:
        lines.append(f"| {r['method']:<12} | {r['steps']:>11} | {r['best_step']:>13} | {r['val']:>9.1f} | {r['test']:>10.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cliport quickstart", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="cliport-quickstart", help="output folder")
    p.add_argument("--task", default=TASK)
    p.add_argument("--demos", type=int, default=3, help="training demonstrations")
    p.add_argument("--steps", type=int, default=12, help="training iterations per method")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--episodes", type=int, default=2, help="val and test episodes")
    p.add_argument("--workers", type=int, default=1, help="demo generation workers")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", nargs="+", default=["cliport", "transporter"])
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    import torch

    from cliport import train as tr  # first: see the note on torch._dynamo in train.py
    from cliport import data
    from cliport import evaluate as ev
    from cliport import show

    start = time.perf_counter()
    out = Path(args.out)
    data_dir = out / "data"
    print("cliport quickstart: the encoders are RANDOMLY INITIALISED (no pretrained CLIP weights offline),")
    print("so these numbers show the pipeline working; they are not the paper's results.")
    print(f"task {args.task}: {args.demos} train demos, {args.episodes} val and {args.episodes} test episodes; "
          f"{args.steps} training steps at batch {args.batch_size}; torch threads {torch.get_num_threads()}",
          flush=True)

    t0 = time.perf_counter()
    for split, n in (("train", args.demos), ("val", args.episodes), ("test", args.episodes)):
        have = 0
        try:
            have = len(data.seeds(data_dir, args.task, split))
        except (FileNotFoundError, ValueError):
            pass
        if have < n:
            data.generate(args.task, split, n, data_dir, workers=args.workers)
    print(f"[1/4] demos ready in {time.perf_counter() - t0:.0f} s ({data_dir})", flush=True)

    rows = []
    save_steps = sorted({max(1, args.steps // 2), args.steps})
    for method in args.methods:
        run = out / "runs" / method
        overrides = QUICKSTART_OVERRIDES.get(method, []) + COMMON_OVERRIDES
        t0 = time.perf_counter()
        tr.train(method, args.task, args.demos, args.steps, run, batch_size=args.batch_size,
                 overrides=overrides, data_dir=data_dir, seed=args.seed, save_steps=save_steps,
                 progress=not args.no_progress)
        t_train = time.perf_counter() - t0
        t0 = time.perf_counter()
        val = ev.evaluate(run, args.task, "val", args.episodes, "all", data_dir=data_dir,
                          progress=not args.no_progress)
        test = ev.evaluate(run, args.task, "test", args.episodes, "best", data_dir=data_dir,
                           progress=not args.no_progress)
        t_eval = time.perf_counter() - t0
        print(f"[2-3/4] {method}: trained in {t_train:.0f} s ({args.steps / t_train:.2f} it/s), "
              f"evaluated in {t_eval:.0f} s", flush=True)
        rows.append({"method": method, "steps": args.steps, "best_step": val["best"]["step"],
                     "val": val["best"]["score"], "test": test["selected"]["score"]})

    table = _print_table(rows)
    print("\n[4/4] scores (mean % over the episodes; random-init encoders, not the paper's numbers):")
    print(table)
    (out / "table.md").write_text(table + "\n")

    picture = out / "affordances.png"
    seed = ev.split_seeds(data_dir, args.task, "test", 1)[0]
    show.show(out / "runs" / args.methods[0], args.task, seed, out=picture, checkpoint="best", split="test")
    print(f"\naffordance picture: {picture}")
    total = time.perf_counter() - start
    print(f"total wall time: {total / 60:.1f} min")
    (out / "quickstart.json").write_text(json.dumps({"rows": rows, "wall_time_s": total}, indent=1) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
