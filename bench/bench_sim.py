"""Simulator speed: one JSON line per task with seconds per reset, per oracle step (oracle
query + pick-and-place + settle + observation), per observation render (three 640x480 cameras
+ fusion), oracle episodes per minute, the renderer used, and the split of an episode's wall
time into physics, camera rendering, heightmap fusion, the oracle's view and the rest, plus the
time to encode and write one episode file.

Each figure is given twice: wall-clock seconds and process CPU seconds (``cpu_*``, all threads
of this process). On a machine shared with other work the CPU figures are the better estimate
of what an idle machine does; ``load_avg_1min`` says how busy it was.

    python bench/bench_sim.py [--tasks put-block-in-bowl-seen-colors ...] [--episodes 5]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections import defaultdict

DEFAULT_TASKS = ("put-block-in-bowl-seen-colors", "stack-block-pyramid-seq-seen-colors", "towers-of-hanoi-seq-seen-colors")


def _instrument(env) -> dict:
    """Accumulate wall seconds per part (physics, camera rendering, heightmap fusion, the
    oracle's own view) by wrapping the environment's entry points; returns the totals dict."""
    from cliport.envs import heightmap

    totals: dict[str, float] = defaultdict(float)

    def timed(part, fn):
        def wrapper(*a, **k):
            start = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                totals[part] += time.perf_counter() - start
        return wrapper

    env.sim_step = timed("physics", env.sim_step)
    env.render_cameras = timed("render", env.render_cameras)
    env.get_true_image = timed("oracle_view", env.get_true_image)
    heightmap.fused_heightmap = timed("fusion", heightmap.fused_heightmap)
    return totals


def _write_seconds(env, seed: int) -> tuple[float, int]:
    """Seconds and bytes to encode and write one oracle episode as the dataset stores it."""
    from cliport.data.demos import run_episode
    from cliport.data.episode import write_episode

    steps, summary = run_episode(env, seed)
    meta = {"task": env.task_id, "split": "train", "seed": seed, "renderer": summary["renderer"]}
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        nbytes = write_episode(os.path.join(tmp, "episode.npz"), steps, meta)
        return time.perf_counter() - start, nbytes


def bench_task(task_id: str, episodes: int, renderer: str, seed0: int) -> dict:
    from cliport.envs import make

    env = make(task_id, renderer=renderer)
    try:
        env.reset(seed=seed0 + 10_000)  # warm-up: asset generation, plugin, caches
        parts = _instrument(env)
        reset_s, step_s, reset_c, step_c, steps, successes, sim_steps = [], [], [], [], 0, 0, 0
        t_all, c_all = time.perf_counter(), time.process_time()
        for i in range(episodes):
            t0, c0 = time.perf_counter(), time.process_time()
            obs, info = env.reset(seed=seed0 + 2 * i)
            reset_s.append(time.perf_counter() - t0)
            reset_c.append(time.process_time() - c0)
            for _ in range(info["max_steps"]):
                t0, c0 = time.perf_counter(), time.process_time()
                action = env.oracle_action()
                if action is None:
                    break
                obs, reward, terminated, truncated, info = env.step(action)
                step_s.append(time.perf_counter() - t0)
                step_c.append(time.process_time() - c0)
                steps += 1
                if terminated or truncated:
                    break
            sim_steps += info["sim_steps"]
            successes += info["score"] > 0.99
        total, total_c = time.perf_counter() - t_all, time.process_time() - c_all
        split = {k: round(v / episodes, 4) for k, v in sorted(parts.items())}
        split["other"] = round(total / episodes - sum(split.values()), 4)
        write_s, write_bytes = _write_seconds(env, seed0 + 10_002)
        n_render = 5
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_render):
            env._observe()
        render_s, render_c = (time.perf_counter() - t0) / n_render, (time.process_time() - c0) / n_render
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_render):
            env.observer.moved()
            env.get_true_image()
        oracle_view_s, oracle_view_c = (time.perf_counter() - t0) / n_render, (time.process_time() - c0) / n_render
        mean = lambda xs: round(sum(xs) / max(1, len(xs)), 4)  # noqa: E731
        return {
            "task": task_id,
            "renderer": env.renderer,
            "episodes": episodes,
            "success_rate": successes / episodes,
            "s_per_reset": mean(reset_s),
            "s_per_oracle_step": mean(step_s),
            "s_per_render": round(render_s, 4),
            "s_per_oracle_view": round(oracle_view_s, 4),
            "oracle_episodes_per_min": round(60.0 * episodes / total, 2),
            "split_s_per_episode": split,
            "write_s_per_episode": round(write_s, 4),
            "write_bytes_per_episode": write_bytes,
            "cpu_s_per_reset": mean(reset_c),
            "cpu_s_per_oracle_step": mean(step_c),
            "cpu_s_per_render": round(render_c, 4),
            "cpu_s_per_oracle_view": round(oracle_view_c, 4),
            "cpu_oracle_episodes_per_min": round(60.0 * episodes / total_c, 2),
            "actions_per_episode": round(steps / episodes, 2),
            "sim_steps_per_episode": round(sim_steps / episodes, 1),
            "hz": env.hz,
            "cpu_count": os.cpu_count(),
            "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
            "python": platform.python_version(),
        }
    finally:
        env.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--renderer", default=None, choices=("tiny", "egl", "auto"),
                        help="default: the environment's (TinyRenderer, the original's images)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    # PyBullet and its EGL plugin print from C onto stdout: send that to stderr so stdout
    # carries only the JSON lines.
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    for task_id in args.tasks:
        out.write(json.dumps(bench_task(task_id, args.episodes, args.renderer, args.seed)) + "\n")
        out.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
