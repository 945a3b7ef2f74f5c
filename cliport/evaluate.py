"""Evaluation: ``cliport eval`` and :func:`evaluate`.

The paper's workflow (appendix "Evaluation Workflow"): train, score every saved checkpoint on
the validation scenes, pick the best, score that one on the test scenes. Scenes are replayed
exactly: the seeds come from the split's dataset manifest and each episode starts with
``env.reset(seed=seed)`` in an env made with ``mode=split``.

Results, written atomically under ``RUN/eval/<task>/<split>/``:

* ``step-XXXXXXX.json``: every episode (seed, score, steps, success, failure reasons,
  instruction) and the mean score of one checkpoint;
* ``summary.json``: the mean score of every scored checkpoint; on ``val`` the best one
  (``best``), on ``test`` the checkpoint that was tested because it was best on ``val``.

Checkpoint selection rule: the highest mean validation score; ties go to the earliest step
(the fewest training iterations reaching that score).

A score is ``100 x`` the sum of the episode's rewards (the tasks give partial credit).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from cliport import checkpoint as ckpt
from cliport.errors import CliportError

__all__ = ["EpisodeResult", "run_episode", "evaluate", "evaluate_run", "best_checkpoint",
           "split_seeds", "select_best", "main", "result_path", "summary_path", "dataset_renderer"]

#: ``train`` scores the demonstrations' own scenes (an overfitting check, never a reported score).
SPLITS = ("val", "test", "train")


@dataclass
class EpisodeResult:
    seed: int
    score: float
    steps: int
    max_steps: int
    success: bool
    failure_reasons: list[str] = field(default_factory=list)
    instruction: str | None = None


# ----------------------------------------------------------------------------- data access


def split_seeds(data_dir: str | os.PathLike, task: str, split: str, n: int) -> list[int]:
    """The first ``n`` stored scene seeds of ``task``'s ``split`` (from the dataset manifest)."""
    from cliport import data

    seeds = [int(s) for s in data.seeds(data_dir, task, split)]
    if len(seeds) < n:
        where = data.dataset_dir(data_dir, task, split)
        raise ValueError(f"{where}: the {split} split of {task} has {len(seeds)} stored episodes, "
                         f"{n} were requested (generate more with `cliport demos`)")
    return seeds[:n]


def _manifests(data_dir, task: str, split: str, train_task: str | None, field: str) -> dict:
    """``{"train": (path, value), split: (path, value)}`` for the manifests that exist: the
    policy's training data (``train_task``'s train split; ``task``'s when not given) and the
    scenes of ``task``'s ``split``, with the manifest's ``field``."""
    from cliport import data

    found = {}
    for label, folder in (("train", data.dataset_dir(data_dir, train_task or task, "train")),
                          (split, data.dataset_dir(data_dir, task, split))):
        if label not in found and (folder / "manifest.json").is_file():  # split "train": one entry
            found[label] = (folder / "manifest.json", data.load_manifest(folder).get(field))
    return found


def dataset_renderer(data_dir: str | os.PathLike, task: str, split: str, train_task: str | None = None) -> str:
    """The renderer to evaluate ``task``'s ``split`` with: the one recorded in the manifests of
    the policy's training data (the train split of ``train_task``, by default ``task``) and of
    ``split``. Different recorded renderers are an error; datasets that record none give a loud
    warning and the default renderer (:func:`cliport.envs.default_renderer`)."""
    import warnings

    found = _manifests(data_dir, task, split, train_task, "renderer")
    recorded = {r for _, r in found.values() if r is not None}
    if len(recorded) > 1:
        raise ValueError("the datasets were rendered with different renderers: "
                         + ", ".join(f"{path} field 'renderer' = {r!r}" for path, r in found.values()))
    if not recorded:
        warnings.warn(f"{task}: the dataset manifests ({', '.join(str(p) for p, _ in found.values()) or 'none'}) record "
                      "no renderer; evaluating with the default one, whose images may differ from the training data's",
                      stacklevel=2)
        from cliport.envs import default_renderer

        return default_renderer()
    return recorded.pop()


def dataset_physics(data_dir: str | os.PathLike, task: str, split: str, train_task: str | None = None) -> dict:
    """The simulator physics options (``CliportEnv.physics``) to evaluate ``task``'s ``split``
    with: the ones recorded in the manifest of the policy's training data (the train split of
    ``train_task``, by default ``task``; converted original datasets record the original's).
    A ``split`` manifest that records others, or a training manifest that records none
    (datasets written before the options were recorded were simulated with
    ``contact_hold=True, tool_mount='rigid'``), gives a loud warning. Where the training data
    is not here (a policy scored on another task's scenes, a released checkpoint), the
    physics the ``split``'s scenes were simulated with are used; without any record, the
    task's defaults, with a warning."""
    import warnings

    found = _manifests(data_dir, task, split, train_task, "physics")
    if "train" not in found and split in found and found[split][1] is not None:
        return dict(found[split][1])
    trained = found.get("train", (None, None))[1]
    if trained is None:
        warnings.warn(f"{task}: the training dataset's manifest ({found['train'][0] if 'train' in found else 'none'}) "
                      "records no physics options; evaluating with the environment's defaults, which may not be the "
                      "physics the policy was trained on", stacklevel=2)
        return {}
    if split in found and found[split][1] is not None and found[split][1] != trained:
        warnings.warn(f"{task}: the policy was trained on physics {trained!r} ({found['train'][0]}) but the {split} "
                      f"dataset was simulated with {found[split][1]!r} ({found[split][0]}); evaluating with the "
                      "training physics", stacklevel=2)
    return dict(trained)


def goal_image(data_dir: str | os.PathLike, task: str, split: str, seed: int) -> np.ndarray:
    """The goal observation for image-goal policies: the stored demo's final step (as the
    original), as the ``[6, 320, 160]`` policy input."""
    from cliport import data

    return data.read_episode_by_seed(data_dir, task, split, seed).image(-1)


# ----------------------------------------------------------------------------- one episode


@dataclass
class RolloutStep:
    """The state of a rollout after ``step`` actions (0: right after the reset)."""

    step: int
    obs: dict
    info: dict
    action: object | None  # the policy's Action that led here; None at step 0
    reward: float  # of that action
    total: float  # the episode's reward so far (0-1)
    terminated: bool
    truncated: bool
    max_steps: int

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated or self.step >= self.max_steps


def rollout(policy, env, seed: int, goal_kind: str | None = None, goal_obs=None, instruction: str | None = None):
    """Play scene ``seed`` with ``policy``: yields a :class:`RolloutStep` after the reset and
    after each action, until the episode ends or reaches the task's step limit.

    The goal each step: the instruction (``instruction`` if given, else the task's current
    ``lang_goal``), ``goal_obs`` for image-goal policies, or none. The policy is handed the
    env's observation dict as it is (``policy.act(obs, goal)``). The one rollout loop of the
    library (evaluation and ``cliport show`` both use it).
    """
    goal_kind = goal_kind or getattr(policy, "goal_kind", "language")
    obs, info = env.reset(seed=int(seed))
    state = RolloutStep(0, obs, info, None, 0.0, 0.0, False, False, int(info["max_steps"]))  # set at reset by some tasks
    yield state
    while not state.done:
        if goal_kind == "language":
            goal = instruction or state.info["lang_goal"]
        elif goal_kind == "image":
            goal = goal_obs
        else:
            goal = None
        action = policy.act(state.obs, goal)  # act takes the env's observation dict as it is
        obs, reward, terminated, truncated, info = env.step(action.env_action())
        state = RolloutStep(state.step + 1, obs, info, action, float(reward), state.total + float(reward),
                            bool(terminated), bool(truncated), state.max_steps)
        yield state


def run_episode(policy, env, seed: int, goal_kind: str, goal_obs=None) -> EpisodeResult:
    """Replay scene ``seed`` with ``policy`` until done or the task's step limit."""
    reasons = []
    for state in rollout(policy, env, seed, goal_kind, goal_obs):
        if state.step == 0:
            instruction = state.info.get("lang_goal")
            continue
        for key in ("failure", "failure_reason"):
            if state.info.get(key):
                reasons.append(f"step {state.step}: {state.info[key]}")
    total, steps, max_steps, info = state.total, state.step, state.max_steps, state.info
    success = bool(info.get("success", total >= 0.99))
    if not success:
        if steps >= max_steps and not state.terminated:
            reasons.append(f"step limit reached ({max_steps} actions)")
        elif state.truncated and not state.terminated:
            reasons.append("episode truncated by the environment")
        else:
            reasons.append(f"episode ended without success (score {100.0 * total:.1f})")
    return EpisodeResult(seed=int(seed), score=100.0 * total, steps=steps, max_steps=max_steps,
                         success=success, failure_reasons=reasons, instruction=instruction)


# ----------------------------------------------------------------------------- workers


def _load_policy(folder: Path, device: str | None):
    import cliport
    import torch

    # Evaluation needs the spec and the weights only (the optimizer state may have been removed);
    # cliport.load checks the weights against their recorded SHA-256.
    ckpt.verify(folder, only=("spec.json",))
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    policy = cliport.load(folder, device=dev)  # its errors name the file; `main` reports them
    policy.eval()
    return policy


def _episodes_worker(args) -> list[dict]:
    folder, task, split, seeds, data_dir, device, threads, train_task = args
    import torch

    if threads:
        torch.set_num_threads(threads)
    return [asdict(r) for r in _run_seeds(Path(folder), task, split, seeds, data_dir, device, train_task=train_task)]


def _run_seeds(folder: Path, task: str, split: str, seeds: Sequence[int], data_dir, device,
               policy=None, bar=None, train_task: str | None = None) -> list[EpisodeResult]:
    from cliport import envs

    if policy is None:
        policy = _load_policy(folder, device)
    renderer = dataset_renderer(data_dir, task, split, train_task)
    physics = dataset_physics(data_dir, task, split, train_task)  # the training data's simulator physics
    try:  # the dataset's renderer, never silently another one (images differ between renderers)
        env = envs.make(task, mode=split, renderer=renderer, **physics)
    except RuntimeError as e:
        raise ValueError(f"{task}: the dataset was rendered with {renderer!r}, which cannot be used here ({e}); "
                         "evaluate where it loads, or with a dataset rendered by an available renderer") from None
    try:
        out = []
        for seed in seeds:
            goal_obs = goal_image(data_dir, task, split, seed) if policy.goal_kind == "image" else None
            out.append(run_episode(policy, env, seed, policy.goal_kind, goal_obs))
            if bar is not None:
                bar.update(1)
        return out
    finally:
        env.close()


# ----------------------------------------------------------------------------- files


def eval_dir(run_dir, task: str, split: str) -> Path:
    return Path(run_dir) / "eval" / task / split


def result_path(run_dir, task: str, split: str, step: int) -> Path:
    return eval_dir(run_dir, task, split) / f"{ckpt.step_dirname(step)}.json"


def summary_path(run_dir, task: str, split: str) -> Path:
    return eval_dir(run_dir, task, split) / "summary.json"


def _read_result(path: Path, seeds: Sequence[int]) -> dict | None:
    """An earlier result for exactly these seeds, or None."""
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    if [e["seed"] for e in rec.get("episodes", [])] != list(seeds):
        return None
    return rec


def select_best(scores: dict[int, float]) -> tuple[int, float]:
    """Best checkpoint: highest mean score, ties to the earliest step."""
    if not scores:
        raise ValueError("no scored checkpoints to choose from")
    step = min(scores, key=lambda s: (-scores[s], s))
    return step, scores[step]


def best_checkpoint(run_dir, task: str) -> int:
    """The step chosen on validation (``RUN/eval/<task>/val/summary.json``)."""
    path = summary_path(run_dir, task, "val")
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no validation summary; run `cliport eval --run {run_dir} --task {task} "
            "--split val --checkpoint all` first")
    summary = ckpt.read_json(path)
    try:
        return int(summary["best"]["step"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: field 'best.step' missing or not a step number") from None


# ----------------------------------------------------------------------------- API


def evaluate(run_dir, task: str, split: str = "val", episodes: int = 100,
             checkpoint: str | int | None = None, workers: int = 1,
             data_dir: str | os.PathLike | None = None, device: str | None = None,
             progress: bool = True, rescore: bool = False, backend: str = "local",
             address: str | None = None, max_retries: int = 2) -> dict:
    """Score checkpoints of ``run_dir`` on ``episodes`` stored scenes of ``task``/``split``.

    ``checkpoint``: ``all`` (default on val), ``best`` (default on test: the best validation
    checkpoint), ``last`` or a step number. Checkpoints already scored on the same seeds are
    not run again unless ``rescore``. Returns the split's summary. ``backend="ray"`` runs the
    episode workers on Ray (``address``, ``max_retries``: :mod:`cliport.backends`).
    """
    run_dir = Path(run_dir)
    if split not in SPLITS:
        raise ValueError(f"--split: expected one of {', '.join(SPLITS)}, got {split!r}")
    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    if checkpoint is None:
        checkpoint = "best" if split == "test" else "all"
    if not run_dir.is_dir():
        raise FileNotFoundError(f"--run {run_dir}: no such run folder")
    run_json = run_dir / "run.json"
    run_info = ckpt.read_json(run_json) if run_json.is_file() else {}
    train_task = run_info.get("task")  # the policy's training data: its renderer and physics
    if data_dir is None:
        data_dir = run_info.get("data_dir")
        if data_dir is None:
            raise ValueError(f"{run_json}: no data_dir recorded; pass --data")
    data_dir = Path(data_dir)
    if checkpoint == "best":
        step = best_checkpoint(run_dir, task)
        chosen = ckpt.resolve(run_dir, step)
    else:
        chosen = ckpt.resolve(run_dir, checkpoint)
    seeds = split_seeds(data_dir, task, split, episodes)

    scores: dict[int, float] = {}
    path = summary_path(run_dir, task, split)
    if path.is_file():
        old = ckpt.read_json(path)
        if old.get("seeds") == seeds:
            scores = {int(k): float(v) for k, v in old.get("scores", {}).items()}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(chosen) * len(seeds), desc=f"eval {task} {split}", unit="ep", dynamic_ncols=True)
    try:
        for step, folder in chosen:
            out = result_path(run_dir, task, split, step)
            rec = None if rescore else _read_result(out, seeds)
            if rec is None:
                results = _score(folder, task, split, seeds, data_dir, device, workers, bar,
                                 backend=backend, address=address, max_retries=max_retries,
                                 train_task=train_task)
                rec = _record(task, split, step, folder, results)
                ckpt.atomic_write_json(out, rec)
            elif bar is not None:
                bar.update(len(seeds))
            scores[step] = rec["mean_score"]
    finally:
        if bar is not None:
            bar.close()

    summary = {"task": task, "split": split, "n_episodes": len(seeds), "seeds": seeds,
               "scores": {str(s): scores[s] for s in sorted(scores)}}
    if split == "val":
        best_step, best_score = select_best(scores)
        summary["best"] = {"step": best_step, "score": best_score,
                           "rule": "highest mean validation score; ties go to the earliest step"}
    else:
        if checkpoint == "best":
            summary["selected"] = {"step": chosen[0][0], "score": scores[chosen[0][0]],
                                   "rule": "best validation checkpoint"}
        elif path.is_file():
            prev = ckpt.read_json(path)
            if "selected" in prev and int(prev["selected"]["step"]) in scores:
                summary["selected"] = prev["selected"]
    ckpt.atomic_write_json(path, summary)
    return summary


def _score(folder: Path, task: str, split: str, seeds: list[int], data_dir: Path, device,
           workers: int, bar, backend: str = "local", address: str | None = None,
           max_retries: int = 2, train_task: str | None = None) -> list[EpisodeResult]:
    workers = max(1, min(int(workers or 1), len(seeds)))
    if workers == 1 and backend == "local":
        return _run_seeds(folder, task, split, seeds, data_dir, device, bar=bar, train_task=train_task)
    from cliport import backends

    _load_policy(folder, device)  # fail here, with the file named, rather than in every worker
    chunks = [list(c) for c in np.array_split(np.asarray(seeds), workers) if len(c)]
    threads = max(1, (os.cpu_count() or 1) // workers)
    jobs = [(str(folder), task, split, [int(s) for s in c], str(data_dir), device, threads, train_task)
            for c in chunks]
    results: list[EpisodeResult] = []
    from cliport.data.demos import simulator_worker_init

    parent = os.getpid() if backends.watches_parent(backend) else None
    with backends.executor(backend, len(jobs), initializer=simulator_worker_init, initargs=(parent,),
                           address=address, max_retries=max_retries) as pool:
        for chunk in pool.map(_episodes_worker, jobs):
            results.extend(EpisodeResult(**r) for r in chunk)
            if bar is not None:
                bar.update(len(chunk))
    return results


def _record(task, split, step, folder, results: list[EpisodeResult]) -> dict:
    scores = [r.score for r in results]
    return {"task": task, "split": split, "step": step, "checkpoint": folder.name,
            "n_episodes": len(results), "mean_score": float(np.mean(scores)),
            "std_score": float(np.std(scores)), "success_rate": float(np.mean([r.success for r in results])),
            "episodes": [asdict(r) for r in results]}


def evaluate_run(run_dir, task: str, val_episodes: int, test_episodes: int, **kwargs) -> dict:
    """Phases 3 and 4: score every checkpoint on val, then the best one on test."""
    evaluate(run_dir, task, "val", val_episodes, "all", **kwargs)
    return evaluate(run_dir, task, "test", test_episodes, "best", **kwargs)


# ----------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    from cliport.cli_util import add_data_root, command_parser

    p = command_parser(
        "cliport eval", "Evaluate checkpoints on stored val/test scenes.",
        ["cliport eval --run runs/cliport-pbib-n100 --task put-block-in-bowl-seen-colors --split val "
         "--episodes 100 --checkpoint all --workers 4"])
    p.add_argument("--run", required=True, metavar="DIR", help="run folder (from cliport train)")
    p.add_argument("--task", required=True)
    p.add_argument("--split", choices=SPLITS, default="val")
    p.add_argument("--episodes", type=int, default=100, metavar="N", help="episodes to evaluate (default 100)")
    p.add_argument("--checkpoint", default=None,
                   help="best | last | STEP | all (default: best on test, all otherwise)")
    p.add_argument("--workers", type=int, default=1, help="episode worker processes")
    add_data_root(p, "the stored scenes (default: the one the run trained on)", default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--rescore", action="store_true", help="score again even if results exist")
    p.add_argument("--no-progress", action="store_true")
    from cliport.backends import add_arguments as add_backend_arguments

    add_backend_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        summary = evaluate(args.run, args.task, args.split, args.episodes, args.checkpoint,
                           workers=args.workers, data_dir=args.data, device=args.device,
                           progress=not args.no_progress, rescore=args.rescore,
                           backend=args.backend, address=args.address, max_retries=args.max_retries)
    except (CliportError, OSError, ValueError) as e:
        print(f"cliport eval: {e}", file=sys.stderr)
        return 1
    shown = {k: v for k, v in summary.items() if k != "seeds"}
    print(json.dumps(shown, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
