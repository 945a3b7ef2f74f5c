"""Oracle success rate and simulation speed of tasks.

Runs the scripted oracle on seeded episodes and prints one JSON line per episode (score, steps,
seconds for the reset and per action) and one summary line per task (success rate, seconds per
reset, seconds per oracle step, episodes per minute, and the same in CPU seconds). The renderer
may print its own lines on stdout: read the lines that start with "{". Run it by hand, never
inside tests.

    python bench/bench_sim_tasks.py                                     # this file's default tasks
    python bench/bench_sim_tasks.py --tasks align-rope --episodes 10
    python bench/bench_sim_tasks.py --tasks separating-piles-unseen-colors --mode test --seed0 100
    python bench/bench_sim_tasks.py --tasks align-rope --task-options '{"primitive_options": {"height": 0.02, "speed": 0.001}}'
    python bench/bench_sim_tasks.py --tasks block-insertion --contact-hold on --renderer tiny

``--task-options`` (JSON) replaces task options, e.g. a task's eased ``primitive_options``, to
measure the oracle without them. The physics options of ``CliportEnv`` (default: the
environment's own): ``--contact-hold on`` holds the arm where a descent touches something,
``off`` leaves the motors on the descent's next target (the original pressed on);
``--tool-mount constraint`` holds the tool to the arm by fixed constraints (the original's),
``rigid`` makes it links of the robot.
"""
from __future__ import annotations

import argparse
import json
import time

from _machine import cpu_name

DEFAULT_TASKS = (
    "packing-boxes-pairs-seen-colors", "packing-boxes-pairs-unseen-colors", "packing-boxes-pairs-full",
    "separating-piles-seen-colors", "separating-piles-unseen-colors", "separating-piles-full",
    "align-rope",
)


def run_episode(env, seed: int) -> dict:
    start, cpu0 = time.perf_counter(), time.process_time()
    _, info = env.reset(seed=seed)
    reset_s, cpu1 = time.perf_counter() - start, time.process_time()
    lang_goal = info["lang_goal"]
    steps, start = 0, time.perf_counter()
    failure = None
    for _ in range(info["max_steps"]):
        action = env.oracle_action()
        if action is None:
            failure = "oracle gave no action"
            break
        _, _, terminated, truncated, info = env.step(action)
        steps += 1
        failure = info.get("failure", failure)
        if terminated or truncated:
            break
    act_s, cpu2 = time.perf_counter() - start, time.process_time()
    return {"seed": seed, "lang_goal": lang_goal, "score": round(float(info["score"]), 4),
            "success": bool(info["score"] >= 0.99), "steps": steps, "reset_s": round(reset_s, 3),
            "step_s": round(act_s / max(steps, 1), 3), "episode_s": round(reset_s + act_s, 3),
            "sim_steps": int(info["sim_steps"]), "failure": failure,
            # CPU seconds of this process (all its threads): a figure that a loaded machine inflates less
            "reset_cpu_s": round(cpu1 - cpu0, 3), "step_cpu_s": round((cpu2 - cpu1) / max(steps, 1), 3)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--mode", default=None, help="train, val or test (default: test for *-unseen-colors, else train)")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed0", type=int, default=0)
    parser.add_argument("--renderer", default=None, choices=("tiny", "egl", "auto"),
                        help="default: the environment's (TinyRenderer, the original's images)")
    parser.add_argument("--task-options", default=None, help="JSON object of task options")
    parser.add_argument("--contact-hold", choices=("on", "off"), default=None,
                        help="hold the arm where a descent touches something (default: the environment's)")
    parser.add_argument("--tool-mount", choices=("rigid", "constraint"), default=None,
                        help="how the tool is held to the arm (default: the environment's)")
    args = parser.parse_args(argv)
    task_options = json.loads(args.task_options) if args.task_options else None
    physics = {}
    if args.contact_hold is not None:
        physics["contact_hold"] = args.contact_hold == "on"
    if args.tool_mount is not None:
        physics["tool_mount"] = args.tool_mount

    from cliport import envs

    for task in args.tasks:
        mode = args.mode or ("test" if task.endswith("unseen-colors") else "train")
        env = envs.make(task, mode, renderer=args.renderer, task_options=task_options, **physics)
        rows = []
        for k in range(args.episodes):
            row = run_episode(env, args.seed0 + k)
            rows.append(row)
            print(json.dumps({"task": task, "mode": mode, "renderer": env.renderer, "task_options": task_options,
                              "physics": env.physics, **row}), flush=True)
        env.close()
        total_s = sum(r["episode_s"] for r in rows)
        n_steps = sum(r["steps"] for r in rows)
        print(json.dumps({
            "summary": task, "mode": mode, "renderer": rows and env.renderer, "cpu": cpu_name(),
            "task_options": task_options, "physics": env.physics,
            "episodes": len(rows), "successes": sum(r["success"] for r in rows),
            "mean_score": round(sum(r["score"] for r in rows) / max(len(rows), 1), 4),
            "mean_steps": round(n_steps / max(len(rows), 1), 2),
            "s_per_reset": round(sum(r["reset_s"] for r in rows) / max(len(rows), 1), 3),
            "s_per_step": round(sum(r["step_s"] * r["steps"] for r in rows) / max(n_steps, 1), 3),
            "episodes_per_min": round(60 * len(rows) / total_s, 3) if total_s else None,
            "cpu_s_per_reset": round(sum(r["reset_cpu_s"] for r in rows) / max(len(rows), 1), 3),
            "cpu_s_per_step": round(sum(r["step_cpu_s"] * r["steps"] for r in rows) / max(n_steps, 1), 3),
        }), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
