"""Our scenes beside the original simulator's: the same tasks and val seeds, compared as
distributions over scenes (seeds give different scenes in the two simulators).

For each task it prints, for this simulator and for the original's recorded first observations
and oracle results (a folder of ``<task>/seedN_obs0.npz`` + ``<task>/results.json``, or the
figures written from one with ``--write-reference``), the mean over scenes with its 95 % interval
(Wilson for the oracle's success, a bootstrap of the mean otherwise) of: oracle success and
actions per episode; object cells, their connected pieces and the median piece size; the mean
gray level of object and table cells; the table's height; empty cells
(:mod:`cliport.envs.scene_stats`).

    python bench/bench_original_scenes.py --reference REF/original-val-seeds-1-19
    python bench/bench_original_scenes.py --reference REF/original-val-seeds-1-19 \
        --write-reference tests/data/original_scenes.json
    python bench/bench_original_scenes.py --reference-figures tests/data/original_scenes.json \
        --tasks block-insertion towers-of-hanoi-seq-seen-colors --seeds 1 3 5 --json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from _machine import device_name

from cliport.envs import scene_stats


def original_figures(folder: Path) -> dict[str, dict[str, dict[str, float]]]:
    """task -> seed (str) -> figures, from the original's recorded files."""
    out = {}
    for task_dir in sorted(p for p in folder.iterdir() if (p / "results.json").is_file()):
        results = {int(r["seed"]): r for r in json.loads((task_dir / "results.json").read_text())}
        per_seed = {}
        for seed, r in sorted(results.items()):
            npz = task_dir / f"seed{seed}_obs0.npz"
            if not npz.is_file():
                continue
            with np.load(npz) as d:
                figures = scene_stats.observation_figures(d["cmap"], d["hmap"])
            figures.update(oracle_success=100.0 if r["success"] else 0.0, actions=float(r["n_actions"]))
            per_seed[str(seed)] = figures
        out[task_dir.name] = per_seed
    return out


def ours(task: str, seeds: list[int], renderer: str | None) -> dict[str, dict[str, float]]:
    from cliport import envs

    env = envs.make(task, mode="val", renderer=renderer)
    try:
        return {str(s): scene_stats.oracle_figures(env, s)[0] for s in seeds}
    finally:
        env.close()


def _cell(summary: dict, name: str) -> str:
    if name not in summary:
        return "n/a"
    s = summary[name]
    return f"{s['mean']:.4g} [{s['low']:.4g}, {s['high']:.4g}] ({s['n']})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--reference", type=Path, help="folder of the original's recorded scenes (<task>/...)")
    src.add_argument("--reference-figures", type=Path, help="JSON written by --write-reference")
    p.add_argument("--write-reference", type=Path, default=None,
                   help="write the original's per-scene figures to this JSON file and stop")
    p.add_argument("--tasks", nargs="+", default=None, help="default: every task of the reference")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="default: the reference's seeds")
    p.add_argument("--renderer", default=None, help="default: the environment's default (TinyRenderer)")
    p.add_argument("--json", action="store_true", help="one JSON line per task instead of the tables")
    args = p.parse_args(argv)

    if args.reference is not None:
        reference = original_figures(args.reference)
    else:
        reference = json.loads(args.reference_figures.read_text())["tasks"]
    if args.write_reference is not None:
        args.write_reference.parent.mkdir(parents=True, exist_ok=True)
        payload = {"source": "the original CLIPort environment's first observations and oracle results "
                             "(val seeds), figures of cliport.envs.scene_stats", "tasks": reference}
        args.write_reference.write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")
        return 0
    tasks = args.tasks or sorted(reference)
    unknown = [t for t in tasks if t not in reference]
    if unknown:
        p.error(f"no reference scenes for {unknown}; the reference has {sorted(reference)}")
    if not args.json:
        print(f"Machine: {device_name('cpu')}\n")
    for task in tasks:
        seeds = args.seeds or sorted(int(s) for s in reference[task])
        t0 = time.perf_counter()
        mine = ours(task, seeds, args.renderer)
        a, b = scene_stats.summarize(list(mine.values())), scene_stats.summarize(list(reference[task].values()))
        if args.json:
            print(json.dumps({"bench": "original_scenes", "task": task, "seeds": seeds, "ours": a, "original": b,
                              "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
            continue
        print(f"### {task} (ours: val seeds {seeds[0]}-{seeds[-1]}, {len(seeds)} scenes; "
              f"{time.perf_counter() - t0:.0f} s)\n")
        print("| figure | unit | ours | original |\n|---|---|---|---|")
        for name, unit in scene_stats.FIGURES.items():
            print(f"| {name} | {unit} | {_cell(a, name)} | {_cell(b, name)} |")
        print(flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
