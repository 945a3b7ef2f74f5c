"""The default renderer against TinyRenderer (the original benchmark's), task by task.

For every task variant and val seed: the first observation under TinyRenderer, under the
default renderer and under EGL; the mean absolute colour difference of each against
TinyRenderer's on object cells (higher than 3 mm) and table cells, the objects' brightness
ratio, the separating-piles target-square count (cells within 40 levels of the square's
nominal colour; the original's observations show 170-235), and the seconds per reset of each
renderer. Then, with ``--lighting``, what each lighting option of ``getCameraImage`` changes
under each renderer (0.00: the renderer ignores it), and ``--light-sweep`` the best EGL light
direction on a grid. The bound the default must meet: object <= 3/255, table <= 2/255, target
squares within 25 % of TinyRenderer's.

    python bench/bench_renderers.py                       # every task, val seeds 1-3
    python bench/bench_renderers.py --tasks separating-piles-seen-colors --lighting --light-sweep

Prints one JSON line per task and seed, then a markdown table (the worst seed per task).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
from _machine import cpu_name

OBJECT_BOUND, TABLE_BOUND, SQUARE_BOUND = 3.0, 2.0, 0.25


def first_observation(task: str, seed: int, renderer: str | None):
    from cliport import envs

    env = envs.make(task, mode="val") if renderer is None else envs.make(task, mode="val", renderer=renderer)
    try:
        start = time.perf_counter()
        obs, info = env.reset(seed=seed)
        return obs, info, time.perf_counter() - start
    finally:
        env.close()


def measure(task: str, seed: int) -> dict:
    from cliport.envs import renderers as rc

    tiny, info, tiny_s = first_observation(task, seed, "tiny")
    row = {"task": task, "seed": seed, "tiny_reset_s": round(tiny_s, 3)}
    for name, renderer in (("default", None), ("egl", "egl")):
        try:
            obs, got, seconds = first_observation(task, seed, renderer)
        except RuntimeError as e:  # EGL does not load here
            row[name] = {"error": str(e)}
            continue
        d = rc.colour_difference(obs, tiny)
        row[name] = {"renderer": got["renderer"], "object": round(d["object"], 2), "table": round(d["table"], 2),
                     "brightness": round(d["brightness"], 3), "reset_s": round(seconds, 3)}
        if task.startswith("separating-piles"):
            row[name]["target_square"] = rc.target_square_pixels(obs, info["lang_goal"])
    row["object_cells"] = int((tiny["height"] > rc.OBJECT_HEIGHT).sum())
    if task.startswith("separating-piles"):
        row["tiny_target_square"] = rc.target_square_pixels(tiny, info["lang_goal"])
    return row


def meets_bound(row: dict, name: str = "default") -> bool:
    r = row[name]
    if "error" in r or r["object"] > OBJECT_BOUND or r["table"] > TABLE_BOUND:
        return False
    if "target_square" in r:
        return abs(r["target_square"] - row["tiny_target_square"]) <= SQUARE_BOUND * row["tiny_target_square"]
    return True


def lighting(task: str, seed: int) -> list[dict]:
    from cliport import envs
    from cliport.envs import renderers as rc

    rows = []
    for renderer in ("tiny", "egl"):
        env = envs.make(task, mode="val", renderer=renderer)
        try:
            env.reset(seed=seed)
            rows.append({"renderer": renderer, **{k: round(v, 2) for k, v in rc.lighting_sensitivity(env).items()}})
        finally:
            env.close()
    return rows


def light_sweep(task: str, seed: int) -> list[dict]:
    """EGL's colour difference against TinyRenderer for light directions on a 30-degree grid."""
    from cliport import envs
    from cliport.envs import cameras
    from cliport.envs import renderers as rc

    tiny, _, _ = first_observation(task, seed, "tiny")
    saved = cameras.LIGHT_DIRECTION
    out = []
    env = envs.make(task, mode="val", renderer="egl")
    try:
        for azimuth in range(0, 360, 30):
            for elevation in (20, 40, 60, 75, 89):
                a, e = np.deg2rad(azimuth), np.deg2rad(elevation)
                cameras.LIGHT_DIRECTION = tuple(100.0 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]))
                obs, _ = env.reset(seed=seed)
                d = rc.colour_difference(obs, tiny)
                out.append({"azimuth": azimuth, "elevation": elevation, "object": round(d["object"], 2),
                            "table": round(d["table"], 2)})
    finally:
        cameras.LIGHT_DIRECTION = saved
        env.close()
    return sorted(out, key=lambda r: r["object"])


def main() -> None:
    from cliport import envs

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=None, help="default: every task but the Google-object ones")
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--lighting", action="store_true", help="what each lighting option changes (first task, seed)")
    parser.add_argument("--light-sweep", action="store_true", help="EGL light directions on a grid (first task, seed)")
    args = parser.parse_args()
    tasks = args.tasks or [t for t in envs.list_tasks() if "google" not in t]
    print(json.dumps({"cpu": cpu_name(), "default_renderer": envs.default_renderer()}), flush=True)
    if args.lighting:
        for r in lighting(tasks[0], args.seeds[0]):
            print(json.dumps({"lighting": tasks[0], "seed": args.seeds[0], **r}), flush=True)
    if args.light_sweep:
        best = light_sweep(tasks[0], args.seeds[0])
        print(json.dumps({"light_sweep": tasks[0], "seed": args.seeds[0], "best": best[:3], "grid": len(best)}), flush=True)
    rows = []
    for task in tasks:
        for seed in args.seeds:
            row = measure(task, seed)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print("\n| task | default | object (worst seed) | table | EGL object | EGL table | EGL brightness | "
          "target squares tiny / default / EGL | s per reset tiny / EGL | default meets bound |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for task in tasks:
        rs = [r for r in rows if r["task"] == task]
        d, e = [r["default"] for r in rs], [r["egl"] for r in rs]
        egl_ok = all("error" not in x for x in e)

        def worst(xs, key):
            return max(x[key] for x in xs) if all(key in x for x in xs) else float("nan")

        squares = "–"
        if "tiny_target_square" in rs[0]:
            squares = ", ".join(f"{r['tiny_target_square']} / {r['default'].get('target_square')} / "
                                f"{r['egl'].get('target_square', '–')}" for r in rs)
        print(f"| {task} | {d[0].get('renderer')} | {worst(d, 'object'):.2f} | {worst(d, 'table'):.2f} | "
              + (f"{worst(e, 'object'):.1f} | {worst(e, 'table'):.1f} | "
                 f"{min(x['brightness'] for x in e):.2f}-{max(x['brightness'] for x in e):.2f} | " if egl_ok
                 else "– | – | – | ")
              + f"{squares} | {np.mean([r['tiny_reset_s'] for r in rs]):.2f} / "
              + (f"{np.mean([x['reset_s'] for x in e]):.2f}" if egl_ok else "–")
              + f" | {'yes' if all(meets_bound(r) for r in rs) else 'NO'} |")


if __name__ == "__main__":
    main()
