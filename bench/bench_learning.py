"""Learning curves: does training make a policy better at a task, measured in the simulator?

For each demo count (and each preset) this trains one run with checkpoints at step 0 (the
untrained policy: the floor of the curve) and at ``--save-steps``, scores every checkpoint on
the same stored val scenes, and prints one JSON line per checkpoint (with the machine, the
switches and the training seconds up to that checkpoint); ``--paper TABLE`` adds the paper's
score of each curve's cell from a table file, and draws it. Curves are written to
``OUT/<preset>-<task>-n<demos>/curve.jsonl`` and ``curve.png``, and all curves of the call to
``OUT/<name>.png`` and ``OUT/<name>.jsonl``. Runs resume: calling again with more steps extends
the curves without redoing finished checkpoints or scored scenes.

    python bench/bench_learning.py --preset transporter --task block-insertion --demos 1 10 \
        --steps 1000 --save-steps 100 250 500 1000 --episodes 20 --amp bf16 --channels-last
    python bench/bench_learning.py --preset transporter --task packing-boxes --demos 10 --steps 300 \
        --save-steps 100 200 --episodes 10 --paper ablations/demo_conditioned.yaml
    python bench/bench_learning.py --preset cliport transporter --task put-block-in-bowl-seen-colors \
        --demos 10 --steps 400 --set-cliport streams.semantic.vision.weights=null \
        --set-cliport streams.semantic.text.weights=null
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from _machine import device_name

from cliport.cli_util import add_data_root, add_output


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", nargs="+", default=["transporter"])
    p.add_argument("--task", required=True)
    p.add_argument("--demos", type=int, nargs="+", default=[1, 10], metavar="N",
                   help="training demonstrations, one run per count (default 1 10)")
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--save-steps", type=int, nargs="+", required=True)
    p.add_argument("--episodes", type=int, default=20, metavar="N", help="val episodes per checkpoint")
    p.add_argument("--split", default="val", choices=["val", "test", "train"])
    p.add_argument("--set", dest="sets", action="append", default=[], help="spec override for every preset")
    p.add_argument("--set-cliport", dest="sets_cliport", action="append", default=[],
                   help="spec override for presets other than transporter (e.g. random-init encoders)")
    p.add_argument("--amp", default=None, choices=["bf16", "fp16"])
    p.add_argument("--channels-last", action="store_true")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=None, help="Adam's learning rate (default: the paper's 1e-4)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--eval-workers", type=int, default=1, metavar="N",
                   help="processes that score each checkpoint's scenes in the local pool (default 1)")
    add_output(p, "output folder: a run folder per preset and demo count, the combined plot "
                  "(default %(default)s)", default="bench-runs/learning")
    add_data_root(p, "where the demos go and are reused from (default: OUT/data)", default=None)
    p.add_argument("--paper", default=None, metavar="TABLE",
                   help="a table file (ablations/*.yaml): draw the paper's score of each curve's cell")
    p.add_argument("--paper-row", default=None, metavar="LABEL",
                   help="the table's row to take it from (default: the first single-task row of the preset)")
    p.add_argument("--name", default=None, help="file name of the combined plot (default from task)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    from cliport.allocator import retain_freed_memory
    from cliport.learning import learning_curve, paper_reference, plot_curves

    retain_freed_memory()
    out = Path(args.out)
    data_dir = Path(args.data) if args.data else out / "data"
    curves = []
    for preset in args.preset:
        overrides = list(args.sets) + ([] if preset == "transporter" else list(args.sets_cliport))
        for demos in args.demos:
            reference = (None if args.paper is None
                         else paper_reference(args.paper, preset, args.task, demos, row=args.paper_row))
            t0 = time.perf_counter()
            records = learning_curve(preset, args.task, demos, args.steps, out / f"{preset}-{args.task}-n{demos}",
                                     save_steps=args.save_steps, episodes=args.episodes, split=args.split,
                                     overrides=overrides or None, data_dir=data_dir, seed=args.seed,
                                     batch_size=args.batch_size, amp=args.amp, channels_last=args.channels_last,
                                     label=f"{preset} n={demos}", progress=sys.stderr.isatty(), lr=args.lr,
                                     reference=reference, eval_workers=args.eval_workers)
            for r in records:
                print(json.dumps({"bench": "learning", "device": device_name("cpu"),
                                  "threads": torch.get_num_threads(), **r}), flush=True)
            print(json.dumps({"bench": "learning", "preset": preset, "task": args.task, "demos": demos,
                              "wall_seconds_this_call": time.perf_counter() - t0}), flush=True)
            curves.append(records)
    name = args.name or f"{args.task}"
    plot_curves(curves, out / f"{name}.png", title=f"{args.task}: {args.split} score vs training steps")
    (out / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for c in curves for r in c))
    return 0


if __name__ == "__main__":
    sys.exit(main())
