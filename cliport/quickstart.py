"""``cliport quickstart``: the whole workflow on a CPU, ending with a policy that has learned.

demos -> train -> score the untrained policy (step 0) and every checkpoint on val scenes ->
score the best on test -> print a table of trained against untrained, with a learning-curve
picture and an affordance picture.

By default it trains the one-stream Transporter on block-insertion (the easiest task of the
Transporter literature: the paper's Transporter solves 97 % of val scenes from one demo) from a
few demos, with the speed switches and the summed loss of ``CPU_RECIPE``. ``--methods
transporter cliport`` adds the two-stream CLIPort (random-init encoders: pretrained CLIP cannot
be fetched offline) on the language task ``--language-task``; that needs about 9 GB of memory
and far more time than the default. Figures: ``bench/README.md``.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from cliport.cli_util import add_data_root, add_output, command_parser

__all__ = ["main", "CPU_RECIPE", "QUICKSTART_OVERRIDES", "cpu_has_fast_bf16"]

TASK = "block-insertion"
LANGUAGE_TASK = "put-block-in-bowl-seen-colors"

#: Spec switches for training on a CPU in minutes: the two speed switches of README "Speed" and
#: the summed loss (Ravens' reduction). With the paper's mean-reduced loss every gradient is
#: divided by the R*H*W logits (about 1e-8) and Adam's epsilon dominates for the first hundreds
#: of steps; bench/README.md has the measured effect. Not the paper's numerics.
CPU_RECIPE = ["place.query_rotation=features", "pick.pad_to_square=false",
              "pick.loss_reduction=sum", "place.loss_reduction=sum"]

#: Per preset: random-init encoders (no downloads).
QUICKSTART_OVERRIDES = {
    "cliport": ["streams.semantic.vision.weights=null", "streams.semantic.text.weights=null"],
    "transporter": [],
}


def cpu_has_fast_bf16() -> bool:
    """True when the CPU has bf16 matrix instructions (AMX or AVX512-BF16), where bf16
    autocast is about twice as fast as fp32; elsewhere it is slower, so fp32 is used."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool({"amx_bf16", "avx512_bf16"} & flags)
    except OSError:
        pass
    return False


def _table(rows: list[dict]) -> str:
    cols = [("method", "method", "s"), ("task", "task", "s"), ("demos", "demos", "d"), ("steps", "steps", "d"),
            ("untrained val", "untrained", ".1f"), ("trained val", "val", ".1f"), ("best step", "best_step", "d"),
            ("test", "test", ".1f")]
    cells = [[format(r[key], fmt) for _, key, fmt in cols] for r in rows]
    widths = [max([len(name)] + [len(c[i]) for c in cells]) for i, (name, _, _) in enumerate(cols)]
    lines = ["| " + " | ".join(name.ljust(w) for (name, _, _), w in zip(cols, widths)) + " |",
             "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    for c in cells:
        lines.append("| " + " | ".join(v.ljust(w) if f == "s" else v.rjust(w)
                                       for v, w, (_, _, f) in zip(c, widths, cols)) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = command_parser("cliport quickstart", __doc__.splitlines()[0],
                       ["cliport quickstart --demos 5 --steps 120 --episodes 10 --out cliport-quickstart"])
    add_output(p, "output folder: a run folder per method, table.md, learning.png, affordances.png "
                  "(default %(default)s)", default="cliport-quickstart")
    add_data_root(p, "where the demos go and are reused from (default: OUT/data)", default=None)
    p.add_argument("--task", default=TASK, help="task of the Transporter (default %(default)s)")
    p.add_argument("--language-task", default=LANGUAGE_TASK, help="task of the language-conditioned methods")
    p.add_argument("--demos", type=int, default=5, metavar="N", help="training demonstrations (default %(default)s)")
    p.add_argument("--steps", type=int, default=120, help="training iterations per method")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--episodes", type=int, default=10, metavar="N",
                   help="val and test episodes each (default %(default)s)")
    p.add_argument("--workers", type=int, default=1, help="demo generation workers")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", nargs="+", default=["transporter"])
    p.add_argument("--paper-numerics", action="store_true",
                   help="train with the paper's exact model and mean-reduced loss instead of CPU_RECIPE "
                        "(much slower to learn)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    import torch

    from cliport import train as tr  # noqa: F401  (first: see the note on torch._dynamo in train.py)
    from cliport import evaluate as ev
    from cliport import show
    from cliport.learning import learning_curve, plot_curves

    start = time.perf_counter()
    out = Path(args.out)
    data_dir = Path(args.data) if args.data is not None else out / "data"
    amp = "bf16" if cpu_has_fast_bf16() and not torch.cuda.is_available() else None
    recipe = [] if args.paper_numerics else CPU_RECIPE
    progress = not args.no_progress
    save_steps = sorted({max(1, args.steps // 3), max(1, 2 * args.steps // 3), args.steps})
    print(f"cliport quickstart: {args.demos} demos, {args.steps} training steps at batch {args.batch_size}, "
          f"{args.episodes} val and {args.episodes} test episodes; torch threads {torch.get_num_threads()}, "
          f"{'bf16 autocast' if amp else 'fp32'}", flush=True)
    if recipe:
        print(f"training recipe for a CPU (not the paper's numerics): {' '.join(recipe)}", flush=True)

    rows, curves = [], []
    for i, method in enumerate(args.methods):
        task = args.task if method in ("transporter", "cliport_nolang", "image_goal") else args.language_task
        run_root = out / method
        overrides = QUICKSTART_OVERRIDES.get(method, []) + recipe
        t0 = time.perf_counter()
        print(f"[{i + 1}/{len(args.methods)}] {method} on {task}: demos, training, scoring "
              f"steps 0, {', '.join(map(str, save_steps))} on val", flush=True)
        records = learning_curve(method, task, args.demos, args.steps, run_root, save_steps=save_steps,
                                 episodes=args.episodes, overrides=overrides, data_dir=data_dir, seed=args.seed,
                                 batch_size=args.batch_size, amp=amp, label=f"{method} n={args.demos}",
                                 progress=progress)
        from cliport.learning import ensure_split

        ensure_split(data_dir, task, "test", args.episodes, workers=args.workers, progress=progress)
        val = ev.evaluate(run_root / "run", task, "val", args.episodes, "all", data_dir=data_dir, progress=progress)
        test = ev.evaluate(run_root / "run", task, "test", args.episodes, "best", data_dir=data_dir,
                           progress=progress)
        seconds = time.perf_counter() - t0
        rows.append({"method": method, "task": task, "demos": args.demos, "steps": args.steps,
                     "untrained": records[0]["score"], "val": val["best"]["score"],
                     "best_step": val["best"]["step"], "test": test["selected"]["score"],
                     "curve": [(r["step"], r["score"]) for r in records], "seconds": seconds})
        curves.append(records)
        trained_s = records[-1]["train_seconds"] or 0.0
        print(f"    {method}: trained {args.steps} steps in {trained_s / 60:.1f} min; val score (%) by step "
              f"{rows[-1]['curve']}; {seconds / 60:.1f} min with demos and scoring", flush=True)

    table = _table(rows)
    print("\nscores: mean % over the episodes. 'untrained val' is the policy before any training step, "
          "'trained val' the best checkpoint on val, 'test' that checkpoint on the test scenes.")
    print(table)
    (out / "table.md").write_text(table + "\n")
    plot_curves(curves, out / "learning.png", title="val score against training steps")
    picture = out / "affordances.png"
    first = rows[0]
    seed = ev.split_seeds(data_dir, first["task"], "test", 1)[0]
    show.show(out / first["method"] / "run", first["task"], seed, out=picture, checkpoint="best", split="test")
    total = time.perf_counter() - start
    print(f"\nlearning curve: {out / 'learning.png'}; affordances of the best checkpoint: {picture}")
    print(f"total wall time: {total / 60:.1f} min")
    (out / "quickstart.json").write_text(json.dumps({"rows": rows, "wall_time_s": total, "amp": amp,
                                                     "recipe": recipe}, indent=1) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
