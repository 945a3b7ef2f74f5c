"""Oracle success rate and simulation speed of the kit, shape and object packing tasks.

Prints one JSON line per episode (score, steps, wall and CPU seconds of the reset and per
action, and how far each released object moved between its release and the end of the
primitive: the drag of the retreating tip) and one summary line per task (success rate,
seconds per reset, seconds per oracle step, episodes per minute). CPU seconds are given beside
wall seconds because on a shared machine the wall clock also counts other processes. Run it by hand, never inside tests.

    python bench/bench_sim_kits.py                              # every variant, 10 episodes each
    python bench/bench_sim_kits.py --tasks packing-shapes --episodes 3 --mode train
    CLIPORT_GOOGLE_OBJECTS=/data/google python bench/bench_sim_kits.py --tasks packing-seen-google-objects-seq
    python bench/bench_sim_kits.py --tasks packing-shapes --task-options '{"primitive_options": {}}'

``--task-options`` (JSON) replaces task options, e.g. the eased ``primitive_options`` (the
slower carry), to measure the oracle without them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from _machine import cpu_name

_OUT = sys.stdout


def _quiet_native_stdout() -> None:
    """Send what native code (PyBullet, EGL) prints on fd 1 to stderr, so stdout holds only the
    JSON lines."""
    global _OUT
    sys.stdout.flush()
    _OUT = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)


def emit(**record) -> None:
    print(json.dumps(record), file=_OUT, flush=True)

#: task -> default mode (the evaluation split where it differs from training)
DEFAULT_TASKS = {
    "assembling-kits-seq-seen-colors": "test",
    "assembling-kits-seq-unseen-colors": "test",
    "assembling-kits-seq-full": "train",
    "packing-shapes": "test",
    "packing-seen-builtin-objects-seq": "train",
    "packing-seen-builtin-objects-group": "train",
    "packing-unseen-builtin-objects-seq": "test",
    "packing-unseen-builtin-objects-group": "test",
}


def _clock():
    return time.perf_counter(), time.process_time()


def _watch_releases(env) -> list:
    """Record (body, position) of the held object at each of the gripper's releases."""
    ee, released = env.ee, []
    release = type(ee).release

    def recording_release():
        if ee.held is not None:
            released.append((ee.held, np.asarray(env.client.getBasePositionAndOrientation(ee.held)[0])))
        release(ee)

    ee.release = recording_release
    return released


def run_episode(env, seed: int) -> dict:
    w0, c0 = _clock()
    _, info = env.reset(seed=seed)
    w1, c1 = _clock()
    lang_goal = info["lang_goal"]
    steps, failure, drags = 0, None, []
    released = _watch_releases(env)
    for _ in range(info["max_steps"]):
        action = env.oracle_action()
        if action is None:
            failure = "oracle gave no action"
            break
        released.clear()
        _, _, terminated, truncated, info = env.step(action)
        for body, at_release in released[-1:]:
            now = np.asarray(env.client.getBasePositionAndOrientation(body)[0])
            drags.append(round(1000.0 * float(np.linalg.norm(now[:2] - at_release[:2])), 2))
        steps += 1
        failure = info.get("failure", failure)
        if terminated or truncated:
            break
    w2, c2 = _clock()
    return {"seed": seed, "lang_goal": lang_goal, "score": round(float(info["score"]), 4),
            "success": bool(info["score"] >= 0.99), "steps": steps,
            "reset_s": round(w1 - w0, 3), "reset_cpu_s": round(c1 - c0, 3),
            "step_s": round((w2 - w1) / max(steps, 1), 3), "step_cpu_s": round((c2 - c1) / max(steps, 1), 3),
            "episode_s": round(w2 - w0, 3), "episode_cpu_s": round(c2 - c0, 3),
            "sim_steps": int(info["sim_steps"]), "failure": failure, "release_drag_mm": drags}


def _mean(rows, key, weight=None):
    if weight is None:
        return round(sum(r[key] for r in rows) / max(len(rows), 1), 3)
    total = sum(r[weight] for r in rows)
    return round(sum(r[key] * r[weight] for r in rows) / max(total, 1), 3)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--mode", default=None, help="train, val or test (default: per task, see DEFAULT_TASKS)")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed0", type=int, default=0)
    parser.add_argument("--renderer", default=None, choices=("tiny", "egl", "auto"),
                        help="default: the environment's (TinyRenderer, the original's images)")
    parser.add_argument("--task-options", default=None, help="JSON object of task options")
    args = parser.parse_args(argv)
    task_options = json.loads(args.task_options) if args.task_options else None
    _quiet_native_stdout()

    from cliport import envs

    for task in args.tasks:
        mode = args.mode or DEFAULT_TASKS.get(task, "train")
        env = envs.make(task, mode, renderer=args.renderer, task_options=task_options)
        rows = []
        for k in range(args.episodes):
            row = run_episode(env, args.seed0 + k)
            rows.append(row)
            emit(task=task, mode=mode, renderer=env.renderer, task_options=task_options, **row)
        renderer = env.renderer
        env.close()
        wall = sum(r["episode_s"] for r in rows)
        cpu = sum(r["episode_cpu_s"] for r in rows)
        emit(**{
            "summary": task, "mode": mode, "renderer": renderer, "cpu": cpu_name(), "task_options": task_options,
            "episodes": len(rows), "successes": sum(r["success"] for r in rows),
            "mean_score": round(sum(r["score"] for r in rows) / max(len(rows), 1), 4),
            "mean_steps": _mean(rows, "steps"),
            "max_release_drag_mm": max((d for r in rows for d in r["release_drag_mm"]), default=None),
            "s_per_reset": _mean(rows, "reset_s"), "cpu_s_per_reset": _mean(rows, "reset_cpu_s"),
            "s_per_step": _mean(rows, "step_s", "steps"), "cpu_s_per_step": _mean(rows, "step_cpu_s", "steps"),
            "episodes_per_min": round(60 * len(rows) / wall, 3) if wall else None,
            "episodes_per_cpu_min": round(60 * len(rows) / cpu, 3) if cpu else None,
        })
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
