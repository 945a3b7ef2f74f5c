"""Oracle demonstration generation: parallel, resumable, deterministic in the set it saves.

Seeds follow the paper's scheme and never overlap between splits: attempt ``k`` of a split uses

* train: ``2k`` (0, 2, 4, ...)
* val: ``2k + 1`` (1, 3, 5, ..., at most 9999)
* test: ``10001 + 2k`` (10001, 10003, ...)

Attempts are made in seed order; an attempt is saved when the oracle's episode reaches a total
reward of at least 0.99, otherwise its reason goes to ``failures.jsonl``. The dataset is the
first ``n`` successful seeds in seed order, whatever the number of workers: workers only run
attempts, the parent decides in seed order, and successful attempts past the n-th (run by
workers that were busy when the n-th success arrived) are removed at the end.

A dataset folder ``<out>/<task>-<split>/`` holds ``manifest.json``, ``failures.jsonl`` and
``episodes/seed-SSSSSS.npz``. Every file is written atomically, so a killed run leaves no half
file that looks whole, and running the same command again continues where it stopped.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import importlib
import json
import multiprocessing
import os
import signal
import sys
import threading
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cliport.errors import CliportError
from cliport.data.episode import (
    EpisodeError,
    Step,
    atomic_write_bytes,
    atomic_write_json,
    read_episode_meta,
    to_json,
    write_episode,
)
from cliport.geometry import BOUNDS, IMAGE_SHAPE, PIXEL_SIZE
from cliport.io import quiet_simulator_import  # noqa: F401  (also imported from here by the CLI)

__all__ = [
    "GENERATOR_VERSION",
    "SPLITS",
    "SUCCESS_REWARD",
    "GenerationError",
    "GenerationReport",
    "split_seed",
    "seed_index",
    "dataset_dir",
    "episode_filename",
    "generate",
    "run_episode",
    "exit_with_parent",
    "check_task_name",
    "simulator_worker_init",
]

GENERATOR_VERSION = 1
SPLITS = ("train", "val", "test")
SUCCESS_REWARD = 0.99
MANIFEST = "manifest.json"
FAILURES = "failures.jsonl"
DATASET_FORMAT = "cliport-dataset"
DATASET_VERSION = 1

EnvFactory = Callable[..., Any]


class GenerationError(CliportError, RuntimeError):
    """Demo generation cannot continue (oracle keeps failing, inconsistent folder, bad option)."""


@dataclass
class GenerationReport:
    """What a call to :func:`generate` did."""

    path: Path
    task: str
    split: str
    n_episodes: int
    n_new: int
    n_failures: int
    n_attempts: int
    seeds: list[int] = field(default_factory=list)
    #: seeds attempted by this call, in the order their results arrived
    attempted: list[int] = field(default_factory=list)


# --------------------------------------------------------------------------------------------
# Seeds and names


def split_seed(split: str, index: int) -> int:
    """The environment seed of attempt ``index`` (0-based) of ``split``."""
    if index < 0:
        raise ValueError(f"attempt index must be >= 0, got {index}")
    if split == "train":
        return 2 * index
    if split == "val":
        seed = 2 * index + 1
        if seed > 9999:
            raise GenerationError(f"val seed {seed} would exceed 9999 and overlap the test seeds")
        return seed
    if split == "test":
        return 10001 + 2 * index
    raise ValueError(f"split must be one of {SPLITS}, got {split!r}")


def seed_index(split: str, seed: int) -> int:
    """Inverse of :func:`split_seed`; raises ``ValueError`` if ``seed`` does not belong to ``split``."""
    if split == "train":
        ok, idx = seed >= 0 and seed % 2 == 0, seed // 2
    elif split == "val":
        ok, idx = 1 <= seed <= 9999 and seed % 2 == 1, (seed - 1) // 2
    elif split == "test":
        ok, idx = seed >= 10001 and seed % 2 == 1, (seed - 10001) // 2
    else:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not ok:
        raise ValueError(f"seed {seed} is not a {split} seed")
    return idx


def dataset_dir(root: str | os.PathLike, task: str, split: str) -> Path:
    """``<root>/<task>-<split>``, the folder layout of the original code."""
    return Path(root) / f"{task}-{split}"


def episode_filename(seed: int) -> str:
    return f"seed-{seed:06d}.npz"


def _seed_from_filename(name: str) -> int | None:
    if name.startswith("seed-") and name.endswith(".npz"):
        try:
            return int(name[5:-4])
        except ValueError:
            return None
    return None


# --------------------------------------------------------------------------------------------
# One episode


def _default_env_factory(task: str, split: str, **options):
    from cliport import envs  # imported lazily: the simulator is an optional dependency

    return envs.make(task, mode=split, **options)


def _resolve_factory(factory: EnvFactory | str | None) -> EnvFactory:
    if factory is None:
        return _default_env_factory
    if isinstance(factory, str):
        module, _, attr = factory.partition(":")
        if not attr:
            raise ValueError(f"env_factory {factory!r}: expected 'module:function'")
        return getattr(importlib.import_module(module), attr)
    return factory


def _camera_images(env, obs, info) -> tuple[np.ndarray, np.ndarray]:
    """Raw camera images of the current observation: ``info["cameras"]`` (cliport.envs with
    ``record_cameras=True``) or ``obs["camera_color"/"camera_depth"]``."""
    cams = info.get("cameras") if isinstance(info, dict) else None
    if isinstance(cams, dict) and "color" in cams and "depth" in cams:
        return np.asarray(cams["color"], np.uint8), np.asarray(cams["depth"], np.float32)
    if "camera_color" in obs and "camera_depth" in obs:
        return np.asarray(obs["camera_color"], np.uint8), np.asarray(obs["camera_depth"], np.float32)
    raise GenerationError(
        "cameras=True: the environment gives neither info['cameras'] (cliport.envs: record_cameras=True) "
        "nor obs['camera_color'/'camera_depth']"
    )


def _camera_description(env) -> Any:
    target = getattr(env, "unwrapped", env)
    cams = getattr(target, "camera_config", None)
    if cams is None:
        cams = getattr(target, "cameras", None)
    if callable(cams):
        cams = cams()
    if cams is None:
        return None
    out = []
    for cam in cams if isinstance(cams, (list, tuple)) else [cams]:
        if dataclasses.is_dataclass(cam):
            cam = {f.name: getattr(cam, f.name) for f in dataclasses.fields(cam) if not f.name.startswith("_")}
        out.append(to_json(cam, "camera_config"))
    return out


def _env_description(env, info: dict) -> dict:
    # physics: the simulator's physics options (CliportEnv.physics), recorded like the renderer
    return {"renderer": to_json(info.get("renderer")), "physics": to_json(info.get("physics")),
            "camera_config": _camera_description(env)}


def _step(obs, info, action, reward, cc, cd) -> Step:
    # copies: an env may reuse its observation buffers and mutate its info dict in place
    return Step(
        color=np.array(obs["color"], dtype=np.uint8, copy=True),
        height=np.array(obs["height"], dtype=np.float32, copy=True),
        info=to_json({k: v for k, v in info.items() if k != "cameras"}, "info"),
        action=None if action is None else {k: np.array(action[k], dtype=np.float64).tolist() for k in ("pick", "place")},
        reward=float(reward),
        camera_color=cc,
        camera_depth=cd,
    )


def run_episode(env, seed: int, *, cameras: bool = False, max_actions: int | None = None) -> tuple[list[Step], dict]:
    """Roll out the oracle from ``env.reset(seed=seed)``.

    Returns the recorded steps (T observations, T-1 actions) and a summary dict with
    ``total_reward``, ``success``, ``reason`` (why it failed, or None) and the env description.
    The number of actions is bounded by ``info['max_steps']`` (or ``max_actions``).
    """
    obs, info = env.reset(seed=seed)
    limit = max_actions if max_actions is not None else int(info.get("max_steps", 0) or 0)
    if limit <= 0:
        raise GenerationError(f"seed {seed}: info['max_steps'] is {info.get('max_steps')!r}; pass max_actions")
    desc = _env_description(env, info)
    steps: list[Step] = []
    reward_in = 0.0
    total = 0.0
    reason = None
    done = False
    for _ in range(limit):
        action = env.oracle_action()
        cc, cd = _camera_images(env, obs, info) if cameras else (None, None)
        if action is None:
            reason = "oracle returned no action"
            break
        steps.append(_step(obs, info, action, reward_in, cc, cd))
        obs, reward, terminated, truncated, info = env.step(action)
        reward_in = float(reward)
        total += reward_in
        if terminated or truncated:
            done = True
            break
    cc, cd = _camera_images(env, obs, info) if cameras else (None, None)
    steps.append(_step(obs, info, None, reward_in if steps else 0.0, cc, cd))
    success = total >= SUCCESS_REWARD
    if not success and reason is None:
        reason = (
            f"total reward {total:.3f} < {SUCCESS_REWARD} after {len(steps) - 1} actions"
            + ("" if done else f" (action limit {limit} reached)")
        )
    summary = {"total_reward": total, "success": success, "reason": None if success else reason, "n_actions": len(steps) - 1, **desc}
    return steps, summary


# --------------------------------------------------------------------------------------------
# Worker side (each worker process builds its env once)

_WORKER: dict[str, Any] = {}
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def exit_with_parent(parent_pid: int) -> None:
    """End this worker process when its parent ``parent_pid`` ends, however the parent died.

    A pool's workers otherwise outlive a parent killed with SIGKILL (they hold both ends of
    their task queue, so they wait for work forever, and one may still be finishing an
    episode). On Linux the kernel sends SIGKILL on the parent's death (``PR_SET_PDEATHSIG``);
    elsewhere a daemon thread polls the parent id once a second.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
        if armed:
            if os.getppid() != parent_pid:  # the parent died before the signal was armed
                os._exit(1)
            return

    def watch() -> None:
        stop = threading.Event()
        while not stop.wait(1.0):
            if os.getppid() != parent_pid:
                os._exit(1)

    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=watch, name="cliport-parent-watch", daemon=True).start()


def check_task_name(task: str) -> None:
    """Raise ``ValueError`` naming the close matches unless ``task`` is a simulated task id
    (checked before anything runs, instead of failing every attempt)."""
    quiet_simulator_import()
    from cliport.envs.tasks import get_task

    try:
        get_task(task)
    except KeyError as e:
        raise ValueError(str(e.args[0])) from None


def simulator_worker_init(parent_pid: int) -> None:
    """Initializer for pools of simulator workers: end with the parent (unless ``parent_pid`` is
    None, as for Ray actors), import PyBullet quietly."""
    if parent_pid is not None:
        exit_with_parent(parent_pid)
    quiet_simulator_import()


def _worker_init(task: str, split: str, factory: EnvFactory | str | None, env_options: dict, sys_path: list[str],
                 own_process: bool = True, parent_pid: int | None = None) -> None:
    if own_process and parent_pid is not None:
        exit_with_parent(parent_pid)
    if own_process and factory is None:
        quiet_simulator_import()
    for p in sys_path:
        if p not in sys.path:
            sys.path.append(p)
    if own_process:  # one thread per worker: the workers themselves are the parallelism
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
    _WORKER.clear()
    _WORKER.update(task=task, split=split, factory=_resolve_factory(factory), env_options=env_options, env=None)


def _worker_env():
    if _WORKER.get("env") is None:
        _WORKER["env"] = _WORKER["factory"](_WORKER["task"], _WORKER["split"], **_WORKER["env_options"])
    return _WORKER["env"]


def _attempt(seed: int, folder: str, cameras: bool, max_actions: int | None) -> dict:
    """Run one seed; write the episode file if it succeeded. Returns a small picklable record."""
    task, split = _WORKER["task"], _WORKER["split"]
    try:
        env = _worker_env()
        steps, summary = run_episode(env, seed, cameras=cameras, max_actions=max_actions)
    except GenerationError:
        raise
    except Exception as e:  # an exception in the simulator is a failed attempt with its reason
        return {"seed": seed, "success": False, "reason": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=5)}
    if not summary["success"]:
        return {"seed": seed, **summary}
    meta = {
        "task": task,
        "split": split,
        "seed": seed,
        "generator_version": GENERATOR_VERSION,
        "renderer": summary["renderer"],
        "physics": summary.get("physics"),
    }
    path = Path(folder) / "episodes" / episode_filename(seed)
    nbytes = write_episode(path, steps, meta)
    return {"seed": seed, **summary, "file": f"episodes/{path.name}", "bytes": nbytes, "n_steps": len(steps)}


# --------------------------------------------------------------------------------------------
# Folder state


def _read_failures(path: Path) -> dict[int, dict]:
    out: dict[int, dict] = {}
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            rec = json.loads(line)
            out[int(rec["seed"])] = rec
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            continue  # a line cut by a kill: that seed is simply attempted again
    return out


def lock_folder(path: Path, error: type[Exception] | None = None,
                message: str = "another demo generation is writing to this folder"):
    """Hold an exclusive lock on ``path/.lock`` for the life of the returned file object; the
    operating system releases it when the process ends, so a killed run never blocks a resume.
    A folder locked by another process raises ``error`` (default ``GenerationError``) naming it."""
    f = open(path / ".lock", "a+b")
    try:
        import fcntl
    except ImportError:  # pragma: no cover - no advisory locks on this platform
        return f
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise (error or GenerationError)(f"{path}: {message}") from None
    return f


class _Folder:
    def __init__(self, path: Path, task: str, split: str):
        self.path, self.task, self.split = path, task, split
        self.episodes_dir = path / "episodes"
        self.episodes_dir.mkdir(parents=True, exist_ok=True)
        self._lock = lock_folder(path)
        try:
            self._scan(path, task, split)
        except BaseException:
            self._lock.close()
            raise

    def _scan(self, path: Path, task: str, split: str) -> None:
        for tmp in list(path.glob(".*.tmp")) + list(self.episodes_dir.glob(".*.tmp")):
            tmp.unlink()  # leftovers of a killed write
        self.successes: dict[int, dict] = {}
        for p in sorted(self.episodes_dir.glob("seed-*.npz")):
            seed = _seed_from_filename(p.name)
            if seed is None:
                continue
            try:
                seed_index(split, seed)
                meta = read_episode_meta(p)
            except (EpisodeError, ValueError) as e:
                raise GenerationError(f"{p}: cannot resume from this file: {e}") from None
            if meta["task"] != task or meta["split"] != split or int(meta["seed"]) != seed:
                raise GenerationError(
                    f"{p}: belongs to task {meta['task']!r} split {meta['split']!r} seed {meta['seed']}, not {task!r} {split!r} {seed}"
                )
            self.successes[seed] = {
                "seed": seed,
                "file": f"episodes/{p.name}",
                "n_steps": int(meta["n_steps"]),
                "total_reward": float(meta["total_reward"]),
                "bytes": p.stat().st_size,
                "renderer": meta.get("renderer"),
                "physics": meta.get("physics"),
            }
        self.failures = _read_failures(path / FAILURES)
        for seed in list(self.failures):
            if seed in self.successes:
                del self.failures[seed]
        self._rewrite_failures()

    def close(self) -> None:
        self._lock.close()

    def _rewrite_failures(self) -> None:
        lines = "".join(json.dumps(self.failures[s]) + "\n" for s in sorted(self.failures))
        atomic_write_bytes(self.path / FAILURES, lines.encode("utf-8"))

    def add_failure(self, rec: dict) -> None:
        rec = {k: to_json(v) for k, v in rec.items() if k in ("seed", "reason", "total_reward", "n_actions", "traceback")}
        self.failures[int(rec["seed"])] = rec
        with open(self.path / FAILURES, "a", encoding="utf-8") as f:
            f.write(json.dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def decided(self, seed: int) -> bool:
        return seed in self.successes or seed in self.failures


def _scan_prefix(folder: _Folder, n: int, max_consecutive: int, max_total: int) -> tuple[list[int], int, str | None]:
    """Walk the decided seeds in order. Returns (first successes up to n, first undecided index
    or -1 when n successes were reached, error message if a failure limit was hit)."""
    chosen: list[int] = []
    consecutive = total = 0
    k = 0
    while True:
        try:
            seed = split_seed(folder.split, k)
        except GenerationError as e:
            return chosen, k, str(e)
        if seed in folder.successes:
            chosen.append(seed)
            consecutive = 0
            if len(chosen) >= n:
                return chosen, -1, None
        elif seed in folder.failures:
            consecutive += 1
            total += 1
            if consecutive >= max_consecutive or total >= max_total:
                last = folder.failures[seed].get("reason")
                which = f"{consecutive} consecutive" if consecutive >= max_consecutive else f"{total} in total"
                return chosen, k, (
                    f"task {folder.task!r} split {folder.split!r}: the oracle failed {which} "
                    f"(last seed {seed}: {last}); see {folder.path / FAILURES}"
                )
        else:
            return chosen, k, None
        k += 1


def _write_manifest(folder: _Folder, chosen: list[int], n: int, complete: bool, cameras: bool, env_options: dict, desc: dict) -> None:
    episodes = [
        {k: folder.successes[s][k] for k in ("file", "seed", "n_steps", "total_reward", "bytes")} for s in chosen
    ]
    manifest = {
        "format": DATASET_FORMAT,
        "version": DATASET_VERSION,
        "task": folder.task,
        "split": folder.split,
        "complete": complete,
        "n_requested": n,
        "n_episodes": len(episodes),
        "seeds": chosen,
        "seed_rule": {"train": "2k", "val": "2k+1 (<= 9999)", "test": "10001+2k"}[folder.split],
        "success_reward": SUCCESS_REWARD,
        "generator": {"name": "cliport.data.demos", "version": GENERATOR_VERSION},
        "renderer": desc.get("renderer"),
        "physics": desc.get("physics"),
        "camera_config": desc.get("camera_config"),
        "cameras_stored": cameras,
        "env_options": to_json(env_options, "env_options"),
        "image": {
            "shape": list(IMAGE_SHAPE),
            "pixel_size": PIXEL_SIZE,
            "bounds": BOUNDS.tolist(),
            "color": "uint8 [T, 320, 160, 3]",
            "height": "uint16 [T, 320, 160], 1e-4 m per unit",
        },
        "n_failures": len(folder.failures),
        "failures_file": FAILURES,
        "episodes": episodes,
    }
    atomic_write_json(folder.path / MANIFEST, manifest)


def _check_manifest(folder: _Folder, cameras: bool, env_options: dict, n: int) -> dict:
    path = folder.path / MANIFEST
    if not path.exists():
        return {}
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise GenerationError(f"{path}: invalid JSON: {e}") from None
    checks = {
        "task": folder.task,
        "split": folder.split,
        "cameras_stored": cameras,
        "env_options": to_json(env_options),
    }
    for key, want in checks.items():
        if key in old and old[key] != want:
            raise GenerationError(f"{path}: field {key!r} is {old[key]!r} but this run asks for {want!r}; use another --data root")
    if int(old.get("n_requested", 0)) > n and old.get("complete"):
        raise GenerationError(
            f"{path}: the folder already holds a complete dataset of {old['n_requested']} episodes; asked for {n}. "
            "Use the first n episodes when training (n_demos) instead of regenerating."
        )
    if isinstance(old.get("converted_from"), dict):
        raise GenerationError(f"{path}: this folder holds a dataset converted from the original code; `cliport demos` "
                              f"does not write into it: rerun `cliport convert original-dataset` to finish or repair it, "
                              f"or use another --data root")
    gen = old.get("generator", {}).get("version")
    if gen is not None and gen != GENERATOR_VERSION:
        raise GenerationError(f"{path}: field 'generator.version' is {gen}, this code writes {GENERATOR_VERSION}; use another --data root")
    return {"renderer": old.get("renderer"), "physics": old.get("physics"), "camera_config": old.get("camera_config")}


class _Generation:
    """One call of :func:`generate`: the folder's decided seeds, the seeds in flight, the
    manifest and the progress bar. Each result goes through :meth:`record`, then
    :meth:`advance` rescans the seed order (first ``n`` successes, first undecided index,
    failure limits) and rewrites the manifest, so an interrupted run resumes from the files."""

    def __init__(self, path: Path, task: str, split: str, n: int, *, cameras: bool, env_options: dict,
                 limits: tuple[int, int], max_actions: int | None, progress: bool):
        self.path, self.task, self.split, self.n = path, task, split, n
        self.cameras, self.env_options, self.limits, self.max_actions = cameras, env_options, limits, max_actions
        self.folder = _Folder(path, task, split)
        self.bar = None
        try:
            self.desc = _check_manifest(self.folder, cameras, env_options, n)
            for s in self.folder.successes.values():
                for key in ("renderer", "physics"):
                    if self.desc.get(key) is None and s.get(key) is not None:
                        self.desc[key] = s[key]
            self.before = set(self.folder.successes)
            self.pending: list[int] = []  # in flight
            self.attempted: list[int] = []  # in the order their results arrived
            self.chosen, self.next_k, self.error = _scan_prefix(self.folder, n, *limits)
            if progress:
                from tqdm import tqdm

                self.bar = tqdm(total=n, initial=len(self.chosen), desc=f"{task}-{split}", unit="ep",
                                dynamic_ncols=True)
        except BaseException:
            self.folder.close()  # the folder's lock is released whatever went wrong here
            raise

    @property
    def complete(self) -> bool:
        return self.next_k == -1

    def attempt(self, seed: int) -> dict:
        """Run ``seed`` in this process (the worker state is set up by the caller)."""
        return _attempt(seed, str(self.path), self.cameras, self.max_actions)

    def next_seeds(self, limit: int) -> list[int]:
        """Up to ``limit`` undecided seeds not in flight, from the first undecided index on."""
        seeds, k = [], max(self.next_k, 0)
        while len(seeds) < limit:
            try:
                s = split_seed(self.split, k)
            except GenerationError:
                break
            if not self.folder.decided(s) and s not in self.pending:
                seeds.append(s)
            k += 1
        return seeds

    def record(self, res: dict) -> None:
        """Keep one attempt's result: a success joins the folder's episodes, a failure its log.
        A result rendered or simulated otherwise than the dataset so far is an error."""
        for key, what, remedy in (("renderer", "rendered with", "the same renderer option"),
                                  ("physics", "simulated with physics", "the same env options")):
            got, have = res.get(key), self.desc.get(key)
            if got is not None and have is not None and got != have:
                raise GenerationError(
                    f"{self.path}: seed {res['seed']} was {what} {got!r} but the dataset uses {have!r}; "
                    f"{'renderers' if key == 'renderer' else 'physics options'} must not be mixed within a dataset "
                    f"(pass {remedy}, or use another --data root)")
        if res["success"]:
            self.folder.successes[res["seed"]] = res
            for key in ("renderer", "physics", "camera_config"):
                if self.desc.get(key) is None and res.get(key) is not None:
                    self.desc[key] = res[key]
        else:
            self.folder.add_failure(res)
        self.attempted.append(res["seed"])

    def advance(self) -> None:
        """Rescan the seed order and rewrite the (incomplete) manifest after new results."""
        self.chosen, self.next_k, self.error = _scan_prefix(self.folder, self.n, *self.limits)
        _write_manifest(self.folder, self.chosen, self.n, False, self.cameras, self.env_options, self.desc)
        if self.bar is not None:
            self.bar.n = len(self.chosen)
            self.bar.set_postfix(failures=len(self.folder.failures), refresh=False)
            self.bar.refresh()

    def run(self, start, slots: int) -> None:
        """Attempt seeds until ``n`` successes or a failure limit, ``slots`` at a time.
        ``start(seed)`` returns the result (run inline) or a future of it (a pool's)."""
        from cliport import backends

        futures: dict = {}

        with backends.cancelling(futures):
            while True:
                if self.error is None and not self.complete:
                    for s in self.next_seeds(slots - len(futures)):
                        result = start(s)
                        if not isinstance(result, cf.Future):  # ran inline
                            done = cf.Future()
                            done.set_result(result)
                            result = done
                        futures[result] = s
                        self.pending.append(s)
                if not futures:
                    break
                done, _ = cf.wait(futures, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    self.pending.remove(futures.pop(fut))
                    self.record(fut.result())
                self.advance()
                if self.error is not None or self.complete:
                    # stop scheduling; let in-flight attempts finish (they are cheap to keep)
                    for fut in list(futures):
                        if fut.cancel():
                            self.pending.remove(futures.pop(fut))

    def finish(self) -> GenerationReport:
        """Write the final manifest (dropping successes beyond the ``n``-th) and report; raises
        when a failure limit was hit."""
        folder = self.folder
        chosen, next_k, error = _scan_prefix(folder, self.n, *self.limits)
        complete = next_k == -1
        if complete:
            keep = set(chosen)
            for seed in sorted(set(folder.successes) - keep):
                if seed > chosen[-1]:
                    (self.path / folder.successes[seed]["file"]).unlink(missing_ok=True)
                    del folder.successes[seed]
                else:  # pragma: no cover - a success below the n-th that is not chosen cannot happen
                    raise GenerationError(f"{self.path}: internal inconsistency at seed {seed}")
        _write_manifest(folder, chosen, self.n, complete, self.cameras, self.env_options, self.desc)
        if error is not None:
            raise GenerationError(error)
        if not complete:  # pragma: no cover - only reachable if seeds ran out without an error
            raise GenerationError(f"{self.path}: generation stopped with {len(chosen)} of {self.n} episodes")
        return GenerationReport(path=self.path, task=self.task, split=self.split, n_episodes=len(chosen),
                                n_new=sum(1 for s in chosen if s not in self.before), n_failures=len(folder.failures),
                                n_attempts=len(self.attempted), seeds=list(chosen), attempted=list(self.attempted))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.folder.close()


# --------------------------------------------------------------------------------------------
# Driver


def generate(
    task: str,
    split: str,
    n: int,
    out: str | os.PathLike,
    workers: int = 1,
    *,
    cameras: bool = False,
    env_factory: EnvFactory | str | None = None,
    env_options: dict | None = None,
    max_consecutive_failures: int = 50,
    max_failures: int | None = None,
    max_actions: int | None = None,
    progress: bool = True,
    backend: str = "local",
    address: str | None = None,
    max_retries: int = 2,
) -> GenerationReport:
    """Generate (or complete) ``n`` successful oracle episodes of ``task`` into ``out/<task>-<split>``.

    ``env_factory(task, split, **env_options)`` builds an environment (default
    ``cliport.envs.make(task, mode=split, **env_options)``); it may be a ``"module:function"``
    string. With ``workers > 1`` each of the ``workers`` spawned processes builds one env.
    Generation stops with :class:`GenerationError` after ``max_consecutive_failures`` failures
    in a row or ``max_failures`` in total (default ``max(100, 2 * n)``), counted in seed order.
    ``backend="ray"`` runs the workers as Ray actors (``address``, ``max_retries``: see
    :mod:`cliport.backends`); the saved episodes are the same files.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if env_factory is None:
        check_task_name(task)
    env_options = dict(env_options or {})
    if cameras and env_factory is None:
        env_options.setdefault("record_cameras", True)
    max_total = max_failures if max_failures is not None else max(100, 2 * n)
    run = _Generation(dataset_dir(out, task, split), task, split, n, cameras=cameras, env_options=env_options,
                      limits=(max_consecutive_failures, max_total), max_actions=max_actions, progress=progress)
    try:
        if run.error is None and not run.complete:
            if workers == 1 and backend == "local":
                _worker_init(task, split, env_factory, env_options, [], own_process=False)
                try:
                    run.run(run.attempt, 1)
                finally:
                    env = _WORKER.get("env")
                    if env is not None and hasattr(env, "close"):
                        env.close()
                    _WORKER.clear()
            else:
                from cliport import backends

                parent = os.getpid() if backends.watches_parent(backend) else None
                with backends.executor(
                    backend, workers, mp_context=multiprocessing.get_context("spawn"), address=address,
                    max_retries=max_retries, initializer=_worker_init,
                    initargs=(task, split, env_factory, env_options, list(sys.path), True, parent),
                ) as pool:
                    run.run(lambda seed: pool.submit(_attempt, seed, str(run.path), cameras, max_actions), workers)
        return run.finish()
    finally:
        run.close()
