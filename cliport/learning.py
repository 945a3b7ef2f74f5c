"""Learning curves: train -> checkpoints at several steps -> score each in the simulator.

:func:`learning_curve` runs one curve: it generates the demonstrations and evaluation scenes
that are missing, trains ``preset`` on ``task`` with a checkpoint at step 0 (the untrained
policy, the floor of the curve) and at every step of ``save_steps``, scores every checkpoint on
the same stored scenes with the evaluator (``cliport.evaluate``), and writes

* ``OUT/curve.jsonl``: one JSON line per checkpoint (step, mean score with its 95 % interval
  over the scored episodes (``ci95``, :mod:`cliport.intervals`), success rate, the training
  loss near that step, the seconds spent training up to it);
* ``OUT/curve.png``: score against training steps, the intervals shaded.

Training and evaluation resume (finished checkpoints and scored scenes are not redone), so a
curve can be extended by calling it again with more steps. ``bench/bench_learning.py`` and
``cliport quickstart`` use it; :func:`plot_curves` draws several curves into one picture.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

from cliport import checkpoint as ckpt
from cliport.intervals import score_interval

__all__ = ["learning_curve", "plot_curves", "read_curve", "ensure_split", "paper_reference"]


def ensure_split(data_dir: Path, task: str, split: str, n: int, workers: int = 1, progress: bool = True) -> list[int]:
    """Generate ``task``'s ``split`` up to ``n`` episodes if fewer are stored; its first ``n`` seeds."""
    from cliport import data

    try:
        have = len(data.seeds(data_dir, task, split))
    except (FileNotFoundError, ValueError):
        have = 0
    if have < n:
        data.generate(task, split, n, data_dir, workers=workers, progress=progress)
    return [int(s) for s in data.seeds(data_dir, task, split)[:n]]


def _loss_near(metrics: list[dict], step: int, window: int = 10) -> dict | None:
    """Mean pick/place loss over the logged steps in ``(step - window, step]``."""
    rows = [m for m in metrics if step - window < int(m["step"]) <= step]
    if not rows:
        return None
    return {k: sum(float(r[k]) for r in rows) / len(rows) for k in ("pick", "place", "total")}


def cliport_goal_kind(preset: str | dict, overrides: Sequence[str] | None = None) -> str:
    """The goal kind (``language``, ``image`` or ``none``) of a preset's resolved spec."""
    import cliport

    spec = cliport.load_spec(preset, list(overrides or [])) if overrides else cliport.load_spec(preset)
    return spec.get("goal", "language")


def read_curve(path: str | Path) -> list[dict]:
    """The records of a ``curve.jsonl``."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def learning_curve(preset: str | dict, task: str, demos: int, steps: int, out: str | Path, *,
                   save_steps: Sequence[int], episodes: int = 10, split: str = "val",
                   overrides: Sequence[str] | None = None, data_dir: str | Path | None = None,
                   seed: int = 0, batch_size: int = 1, amp: str | None = None, channels_last: bool = False,
                   augment: bool = True, eval_workers: int = 1, label: str | None = None,
                   progress: bool = True, lr: float | None = None, reference: dict | None = None) -> list[dict]:
    """Train and score one curve (see the module docstring); returns its records, step 0 first.

    ``split`` is where the checkpoints are scored: ``val`` (the paper's selection split),
    ``test``, or ``train`` (the demonstrations' own scenes: an overfitting check).
    ``augment=False`` trains without the SE(2) augmentation (for overfitting checks).
    ``lr`` is Adam's learning rate (default: the paper's).
    ``reference`` (from :func:`paper_reference`) is added to every record and drawn.
    """
    from cliport import evaluate as ev
    from cliport import train as tr

    out = Path(out)
    data_dir = Path(data_dir) if data_dir is not None else out / "data"
    run = out / "run"
    ensure_split(data_dir, task, "train", demos, progress=progress)
    ensure_split(data_dir, task, split, episodes, progress=progress)

    saves = sorted({0, *(int(s) for s in save_steps if 0 < int(s) <= steps), int(steps)})
    sampler = None
    if not augment:
        from cliport import data

        goal = cliport_goal_kind(preset, overrides)
        sampler = data.TrainSampler(task, n_demos=demos, root=data_dir, seed=seed, goal=goal, augment=False)
    t0 = time.perf_counter()
    result = tr.train(preset, task, demos, steps, run, batch_size=batch_size, overrides=overrides, data_dir=data_dir,
                      seed=seed, save_steps=saves, amp=amp, channels_last=channels_last, progress=progress,
                      log_every=1, sampler=sampler, lr=tr.LR if lr is None else lr)
    train_seconds = time.perf_counter() - t0
    timing_path = out / "train_time.json"
    timing = ckpt.read_json(timing_path) if timing_path.is_file() else {}
    if result.losses:  # this call trained: record its pace (a resumed call adds to it)
        timing = {"seconds": float(timing.get("seconds", 0.0)) + train_seconds,
                  "steps": int(timing.get("steps", 0)) + len(result.losses)}
        ckpt.atomic_write_json(timing_path, timing)
    per_step = timing["seconds"] / timing["steps"] if timing.get("steps") else None

    summary = ev.evaluate(run, task, split, episodes, "all", data_dir=data_dir, workers=eval_workers,
                          progress=progress)
    metrics = []
    metrics_path = run / "metrics.jsonl"
    if metrics_path.is_file():
        metrics = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    records = []
    for step_key, score in summary["scores"].items():
        step = int(step_key)
        rec = ckpt.read_json(ev.result_path(run, task, split, step))
        interval = score_interval([float(e["score"]) for e in rec["episodes"]])
        records.append({
            "label": label or f"{preset if isinstance(preset, str) else 'spec'} {task} n={demos}",
            "preset": preset if isinstance(preset, str) else None, "task": task, "demos": int(demos),
            "split": split, "episodes": len(summary["seeds"]), "step": step, "score": float(score),
            "success_rate": float(rec["success_rate"]), "loss": _loss_near(metrics, step),
            "ci95": [interval.low, interval.high], "ci_method": interval.method,
            "train_seconds": None if per_step is None else per_step * step,
            "overrides": list(overrides or []), "amp": amp, "channels_last": bool(channels_last),
            "batch_size": int(batch_size), "seed": int(seed), "augment": bool(augment),
            **(reference or {}),
        })
    records.sort(key=lambda r: r["step"])
    ckpt.atomic_write_bytes(out / "curve.jsonl", "".join(json.dumps(r) + "\n" for r in records).encode())
    plot_curves([records], out / "curve.png")
    return records


def paper_reference(table_file: str | Path, preset: str, task: str, demos: int,
                    row: str | None = None) -> dict | None:
    """The paper's score for ``preset`` on ``task`` with ``demos`` demonstrations, from a table
    file: ``{"paper": score, "paper_steps": steps, "paper_row": label, "paper_table": name}``, or
    None where the paper reports no such cell. ``row`` names the table's row; by default the first
    single-task row (no ``train_task``) whose preset is ``preset``."""
    from cliport.ablate import TableError, load_table

    table = load_table(table_file)
    if row is not None:
        rows = [r for r in table.rows if r.label == row]
        if not rows:
            raise TableError(f"{table_file}: no row labelled {row!r} (rows: "
                             f"{', '.join(r.label for r in table.rows)})")
    else:
        rows = [r for r in table.rows if r.preset == preset and r.train_task is None]
    if not rows:
        return None
    score = table.paper_score(rows[0], task, int(demos))
    if score is None:
        return None
    return {"paper": float(score), "paper_steps": table.paper_steps, "paper_row": rows[0].paper_label,
            "paper_table": table.name}


def _steps_text(steps: int | None) -> str:
    if not steps:
        return ""
    return f", {steps // 1000}K steps" if steps >= 1000 and steps % 1000 == 0 else f", {steps} steps"


def plot_curves(curves: Sequence[Sequence[dict]], path: str | Path, title: str | None = None) -> Path:
    """Score against training step, one line per curve (records of :func:`learning_curve`)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for records in curves:
        if not records:
            continue
        xs = [r["step"] for r in records]
        ys = [r["score"] for r in records]
        line, = ax.plot(xs, ys, marker="o",
                        label=f"{records[0]['label']} ({records[0]['episodes']} {records[0]['split']} ep.)")
        if all("ci95" in r for r in records):  # the 95 % interval of each point (cliport.intervals)
            ax.fill_between(xs, [r["ci95"][0] for r in records], [r["ci95"][1] for r in records],
                            color=line.get_color(), alpha=0.15, linewidth=0)
        ref = records[-1]
        if ref.get("paper") is not None:  # the paper's reported score, where it was trained far longer
            ax.axhline(ref["paper"], color=line.get_color(), linestyle="--", linewidth=0.8, alpha=0.7)
            ax.plot([xs[-1]], [ref["paper"]], marker="o", markersize=8, markerfacecolor="none",
                    color=line.get_color(), linestyle="none",
                    label=f"paper, {ref['demos']} demos: {ref['paper']:.1f}{_steps_text(ref.get('paper_steps'))}")
    ax.set_xlabel("training steps")
    ax.set_ylabel("mean score (%)")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    ckpt.atomic_write_bytes(path, buf.getvalue())
    return path
