"""Tables of experiments: ``cliport ablate ablations/TABLE.yaml [--scale small] [--out DIR]``.

A table file names the rows (methods: a preset, a label, optional spec overrides and a
training task for multi-task rows), the tasks (columns), the demo counts, the seeds, the
training length and the number of evaluation episodes. A ``scales`` block holds named
variants (``small``) whose keys override the top level.

Every cell (row x task x demos x seed) goes through the paper's four phases:

1. demos: the train/val/test episodes of the task are generated when missing;
2. train: ``cliport.train.train`` (resumes by itself);
3. val: every saved checkpoint is scored on the val scenes, the best is kept;
4. test: the best validation checkpoint is scored on the test scenes.

A cell is finished when its test summary exists (``RUN/eval/<task>/test/summary.json`` with a
selected checkpoint); finished cells are skipped, so an interrupted table resumes. Cells whose
row trains on a group (``train_task: multi-language-conditioned``) share one run per demo count
and seed.

Outputs in ``OUT``: ``table.md`` and ``table.csv`` (methods as rows, task x demos as columns,
mean and spread over seeds, as in the paper), ``cells.csv`` (one line per cell and seed),
``average.png`` (mean score vs demos per method, the paper's average plot) and ``cells.json``.
"""
from __future__ import annotations

import copy
import csv
import io
import json
import sys
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from cliport import checkpoint as ckpt
from cliport import train as _train  # noqa: F401  (imports torch._dynamo before any simulator; see train.py)
from cliport.errors import CliportError

__all__ = ["Table", "load_table", "run_table", "write_outputs", "main", "TableError"]

TOP_KEYS = {"name", "title", "description", "rows", "tasks", "demos", "seeds", "train", "eval",
            "data", "overrides", "scales", "split"}
ROW_KEYS = {"label", "preset", "overrides", "train_task", "train", "note", "tasks"}
TRAIN_KEYS = {"steps", "batch_size", "save_steps", "amp"}
EVAL_KEYS = {"val_episodes", "test_episodes", "workers"}
DATA_KEYS = {"train", "val", "test", "workers"}


class TableError(CliportError, ValueError):
    """A table file is invalid; the message names the file and the field."""


@dataclass
class Row:
    label: str
    preset: str
    overrides: list[str] = field(default_factory=list)
    train_task: str | None = None  # a group (may contain "{task}"); None: train on the column's task
    train: dict = field(default_factory=dict)
    tasks: list[str] | None = None  # the columns this row has (None: all); others show "–"


@dataclass
class Table:
    name: str
    title: str
    rows: list[Row]
    tasks: list[str]
    demos: list[int]
    seeds: list[int]
    train: dict
    eval: dict
    data: dict
    overrides: list[str]
    source: Path
    scale: str | None = None
    split: str = "test"


def _err(path: Path, where: str, msg: str) -> TableError:
    return TableError(f"{path}: {where}: {msg}")


def _overrides_list(value, path: Path, where: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, dict):
        return [f"{k}={json.dumps(v)}" for k, v in value.items()]
    if isinstance(value, list) and all(isinstance(v, str) and "=" in v for v in value):
        return list(value)
    raise _err(path, where, "expected a list of 'dotted.key=value' strings or a mapping")


def _check_keys(node: dict, allowed: set, path: Path, where: str) -> None:
    extra = sorted(set(node) - allowed)
    if extra:
        raise _err(path, where, f"unknown field(s) {', '.join(extra)}; expected {', '.join(sorted(allowed))}")


def load_table(path: str | Path, scale: str | None = None) -> Table:
    """Read and check a table file; ``scale`` selects a ``scales`` entry."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as e:
        raise TableError(f"{path}: cannot read ({e.strerror or e})") from None
    except yaml.YAMLError as e:
        raise TableError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(raw, dict):
        raise TableError(f"{path}: a table file must hold a mapping")
    _check_keys(raw, TOP_KEYS, path, "top level")
    node = copy.deepcopy(raw)
    if scale is not None:
        scales = raw.get("scales") or {}
        if scale not in scales:
            raise _err(path, "scales", f"no scale {scale!r} (have {', '.join(scales) or 'none'})")
        override = scales[scale]
        if not isinstance(override, dict):
            raise _err(path, f"scales.{scale}", "expected a mapping")
        _check_keys(override, TOP_KEYS - {"scales", "name"}, path, f"scales.{scale}")
        for key, value in override.items():
            if key in ("train", "eval", "data") and isinstance(value, dict):
                node[key] = {**(node.get(key) or {}), **value}
            elif key == "overrides":
                node[key] = _overrides_list(node.get(key), path, "overrides") + _overrides_list(
                    value, path, f"scales.{scale}.overrides")
            else:
                node[key] = value
    for key in ("rows", "tasks", "demos"):
        if not node.get(key):
            raise _err(path, key, "missing or empty")
    rows = []
    for i, r in enumerate(node["rows"]):
        where = f"rows[{i}]"
        if not isinstance(r, dict) or "preset" not in r:
            raise _err(path, where, "expected a mapping with at least 'preset'")
        _check_keys(r, ROW_KEYS, path, where)
        train = r.get("train") or {}
        _check_keys(train, TRAIN_KEYS, path, f"{where}.train")
        rows.append(Row(label=str(r.get("label", r["preset"])), preset=str(r["preset"]),
                        overrides=_overrides_list(r.get("overrides"), path, f"{where}.overrides"),
                        train_task=r.get("train_task"), train=dict(train),
                        tasks=None if r.get("tasks") is None else [str(t) for t in r["tasks"]]))
    labels = [r.label for r in rows]
    if len(set(labels)) != len(labels):
        raise _err(path, "rows", "row labels must be unique")
    train = dict(node.get("train") or {})
    _check_keys(train, TRAIN_KEYS, path, "train")
    if "steps" not in train:
        raise _err(path, "train.steps", "missing")
    ev = dict(node.get("eval") or {})
    _check_keys(ev, EVAL_KEYS, path, "eval")
    ev.setdefault("val_episodes", 100)
    ev.setdefault("test_episodes", 100)
    data = dict(node.get("data") or {})
    _check_keys(data, DATA_KEYS, path, "data")
    demos = node["demos"]
    if not all(isinstance(d, int) and d > 0 for d in demos):
        raise _err(path, "demos", "expected positive integers")
    seeds = node.get("seeds", [0])
    if not all(isinstance(s, int) for s in seeds):
        raise _err(path, "seeds", "expected integers")
    data.setdefault("train", max(demos))
    data.setdefault("val", ev["val_episodes"])
    data.setdefault("test", ev["test_episodes"])
    split = node.get("split", "test")
    if split not in ("val", "test"):
        raise _err(path, "split", "expected val or test (which split the table reports)")
    return Table(name=str(node.get("name", path.stem)), title=str(node.get("title", path.stem)),
                 rows=rows, tasks=[str(t) for t in node["tasks"]], demos=list(demos), seeds=list(seeds),
                 train=train, eval=ev, data=data, overrides=_overrides_list(node.get("overrides"), path, "overrides"),
                 source=path, scale=scale, split=split)


# ----------------------------------------------------------------------------- running


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text)


def run_dir_for(out: Path, row: Row, task: str, demos: int, seed: int) -> Path:
    train_task = row.train_task.format(task=task) if row.train_task else task
    return out / "runs" / _slug(row.label) / f"{train_task}-n{demos}-s{seed}"


def train_task_for(row: Row, task: str) -> str:
    return row.train_task.format(task=task) if row.train_task else task


def _available_tasks() -> set[str] | None:
    try:
        from cliport import envs
    except ImportError:
        return None
    for name in ("list_tasks", "task_names"):
        fn = getattr(envs, name, None)
        if callable(fn):
            return set(fn())
    return None


def _group_tasks(name: str, split: str) -> list[str]:
    """The tasks of a multi-task group for ``split`` (a plain task: itself)."""
    from cliport import data

    fn = getattr(data, "group_tasks", None)
    if fn is None:
        return [name]
    return list(fn(name, split))


def _ensure_demos(data_dir: Path, task: str, split: str, n: int, workers: int, parallel: dict | None = None,
                  progress: bool = True) -> None:
    from cliport import data

    have = 0
    try:
        have = len(data.seeds(data_dir, task, split))
    except (FileNotFoundError, ValueError):
        have = 0
    if have < n:
        print(f"[demos] {task} {split}: {have} stored, generating up to {n}", flush=True)
        data.generate(task, split, n, data_dir, workers=workers, progress=progress, **(parallel or {}))


def _cell_finished(run: Path, task: str) -> bool:
    from cliport.evaluate import summary_path

    p = summary_path(run, task, "test")
    if not p.is_file():
        return False
    try:
        return "selected" in json.loads(p.read_text())
    except json.JSONDecodeError:
        return False


def run_cell(table: Table, row: Row, task: str, demos: int, seed: int, out: Path, data_dir: Path,
             progress: bool = True, parallel: dict | None = None) -> dict:
    """All four phases of one cell; returns its record. ``parallel`` (``backend``, ``address``,
    ``max_retries``) says where demo generation and evaluation run (:mod:`cliport.backends`)."""
    parallel = dict(parallel or {})
    from cliport import evaluate as ev
    from cliport import train as tr

    run = run_dir_for(out, row, task, demos, seed)
    rec = {"row": row.label, "preset": row.preset, "task": task, "demos": demos, "seed": seed,
           "run": str(run.relative_to(out))}
    available = _available_tasks()
    train_task = train_task_for(row, task)
    if available is not None and task not in available:
        raise RuntimeError(f"task not available: {task!r} is not a task of this simulator "
                           f"(see `cliport tasks`)")
    timing = _PhaseTimer(run / TIMING_FILE)
    if not _cell_finished(run, task):
        workers = int(table.data.get("workers", 1))
        for t in _group_tasks(train_task, "train"):
            if available is not None and t not in available:
                raise RuntimeError(f"task not available: {t!r} (in {train_task!r}) is not a task of this simulator")
            _ensure_demos(data_dir, t, "train", max(int(table.data["train"]), demos), workers, parallel, progress)
        _ensure_demos(data_dir, task, "val", int(table.data["val"]), workers, parallel, progress)
        _ensure_demos(data_dir, task, "test", int(table.data["test"]), workers, parallel, progress)
        settings = {**table.train, **row.train}
        timing.lap("demos")
        tr.train(row.preset, train_task, demos, int(settings["steps"]), run,
                 batch_size=int(settings.get("batch_size", 1)), overrides=table.overrides + row.overrides,
                 data_dir=data_dir, seed=seed, save_steps=settings.get("save_steps"),
                 amp=settings.get("amp"), progress=progress)
        timing.lap("train")
        ev.evaluate(run, task, "val", int(table.eval["val_episodes"]), "all", data_dir=data_dir,
                    workers=int(table.eval.get("workers", 1)), progress=progress, **parallel)
        timing.lap("val")
        ev.evaluate(run, task, "test", int(table.eval["test_episodes"]), "best", data_dir=data_dir,
                    workers=int(table.eval.get("workers", 1)), progress=progress, **parallel)
        timing.lap("test")
    val = ckpt.read_json(ev.summary_path(run, task, "val"))
    test = ckpt.read_json(ev.summary_path(run, task, "test"))
    rec.update({"status": "done", "best_step": val["best"]["step"], "val": val["best"]["score"],
                "test": test["selected"]["score"], "seconds": timing.read()})
    return rec


#: Wall seconds of each phase of a cell, summed over the invocations that ran it (in its run folder).
TIMING_FILE = "ablate-seconds.json"


class _PhaseTimer:
    """Adds the wall time since the previous lap to a phase's total in ``path`` (atomically), so a
    cell resumed over several invocations reports the time all of them spent on it."""

    def __init__(self, path: Path):
        import time

        self.path, self._clock = path, time.perf_counter
        self._last = self._clock()

    def read(self) -> dict:
        if not self.path.is_file():
            return {}
        return {k: float(v) for k, v in ckpt.read_json(self.path).items()}

    def lap(self, phase: str) -> None:
        now = self._clock()
        totals = self.read()
        totals[phase] = totals.get(phase, 0.0) + (now - self._last)
        self._last = now
        self.path.parent.mkdir(parents=True, exist_ok=True)
        ckpt.atomic_write_json(self.path, totals)


def run_table(table: Table, out: str | Path, data_dir: str | Path | None = None,
              progress: bool = True, parallel: dict | None = None) -> list[dict]:
    """Run (or resume) every cell, then write the outputs. Returns the cell records."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = Path(data_dir) if data_dir is not None else out / "data"
    cells = []
    total = sum(1 for r in table.rows for t in table.tasks if r.tasks is None or t in r.tasks) \
        * len(table.demos) * len(table.seeds)
    i = 0
    for row in table.rows:
        for task in table.tasks:
            for demos in table.demos:
                for seed in table.seeds:
                    if row.tasks is not None and task not in row.tasks:
                        continue
                    i += 1
                    print(f"[{i}/{total}] {row.label} | {task} | {demos} demos | seed {seed}", flush=True)
                    try:
                        cells.append(run_cell(table, row, task, demos, seed, out, data_dir, progress, parallel))
                    except Exception as e:  # a failed cell is recorded and reported, never hidden
                        msg = f"{type(e).__name__}: {e}"
                        print(f"  FAILED: {msg}", file=sys.stderr, flush=True)
                        if not isinstance(e, RuntimeError) or "task not available" not in str(e):
                            traceback.print_exc()
                        cells.append({"row": row.label, "preset": row.preset, "task": task, "demos": demos,
                                      "seed": seed, "status": "failed", "error": msg})
                    write_outputs(table, cells, out)
    write_outputs(table, cells, out)
    return cells


# ----------------------------------------------------------------------------- outputs


def _stats(cells: list[dict], row: str, task: str, demos: int, key: str) -> tuple[float, float, int] | None:
    vals = [c[key] for c in cells if c["row"] == row and c["task"] == task and c["demos"] == demos
            and c.get("status") == "done"]
    if not vals:
        return None
    return float(np.mean(vals)), float(np.std(vals)), len(vals)


def _fmt(stat) -> str:
    if stat is None:
        return "n/a"
    mean, std, n = stat
    return f"{mean:.1f}" if n == 1 else f"{mean:.1f} ± {std:.1f}"


def markdown_table(table: Table, cells: list[dict], key: str | None = None, block: int = 3) -> str:
    key = key or table.split
    lines = [f"# {table.title}", ""]
    scale = f", scale `{table.scale}`" if table.scale else ""
    lines.append(f"{'Test' if key == 'test' else 'Validation'} success scores (mean % over "
                 f"{table.eval[key + '_episodes']} episodes; ± is the standard deviation over "
                 f"{len(table.seeds)} seed(s)) vs. number of training demonstrations. "
                 f"Source: `{table.source.name}`{scale}.")
    lines.append("")
    for start in range(0, len(table.tasks), block):
        tasks = table.tasks[start:start + block]
        header = ["Method"] + [f"{t} ({d})" if j == 0 else f"({d})" for t in tasks for j, d in enumerate(table.demos)]
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "|".join(["---"] + [":---:"] * (len(header) - 1)) + "|")
        for row in table.rows:
            vals = [_fmt(_stats(cells, row.label, t, d, key)) if row.tasks is None or t in row.tasks else "–"
                    for t in tasks for d in table.demos]
            lines.append("| " + " | ".join([row.label] + vals) + " |")
        lines.append("")
    failed = [c for c in cells if c.get("status") == "failed"]
    if failed:
        lines.append("Failed cells:")
        lines.append("")
        for c in failed:
            lines.append(f"- {c['row']} | {c['task']} | {c['demos']} demos | seed {c['seed']}: {c['error']}")
        lines.append("")
    return "\n".join(lines)


def csv_table(table: Table, cells: list[dict], key: str | None = None) -> str:
    key = key or table.split
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method"] + [t for t in table.tasks for _ in table.demos])
    w.writerow(["demos"] + [d for _ in table.tasks for d in table.demos])
    for row in table.rows:
        vals = []
        for t in table.tasks:
            for d in table.demos:
                s = _stats(cells, row.label, t, d, key)
                vals.append("" if s is None else f"{s[0]:.2f}")
        w.writerow([row.label] + vals)
    for row in table.rows:
        vals = []
        for t in table.tasks:
            for d in table.demos:
                s = _stats(cells, row.label, t, d, key)
                vals.append("" if s is None else f"{s[1]:.2f}")
        w.writerow([f"{row.label} (std)"] + vals)
    return buf.getvalue()


def cells_csv(cells: list[dict]) -> str:
    buf = io.StringIO()
    cols = ["row", "preset", "task", "demos", "seed", "status", "best_step", "val", "test", "run", "error"]
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for c in cells:
        w.writerow({k: c.get(k, "") for k in cols})
    return buf.getvalue()


def average_plot(table: Table, cells: list[dict], path: Path, key: str | None = None) -> None:
    """Mean score over tasks vs demos, one line per method; seen and unseen tasks in separate
    panels when the table has both (the paper's average plot). A point is drawn only when every
    task of the panel that the row covers has a score."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    key = key or table.split
    groups = {"seen": [t for t in table.tasks if "unseen" not in t],
              "unseen": [t for t in table.tasks if "unseen" in t]}
    groups = {k: v for k, v in groups.items() if v}
    fig = Figure(figsize=(5 * len(groups), 4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(groups), squeeze=False)
    for ax, (name, tasks) in zip(axes[0], groups.items()):
        for row in table.rows:
            xs, ys = [], []
            covered = [t for t in tasks if row.tasks is None or t in row.tasks]
            for d in table.demos:
                means = [s[0] for t in covered if (s := _stats(cells, row.label, t, d, key)) is not None]
                # A point is the average over all of the row's tasks in the panel, or nothing.
                if covered and len(means) == len(covered):
                    xs.append(d)
                    ys.append(float(np.mean(means)))
            if xs:
                ax.plot(xs, ys, marker="o", label=row.label)
        if len(table.demos) > 1 and max(table.demos) / min(table.demos) >= 10:
            ax.set_xscale("log")
        ax.set_xticks(table.demos)
        ax.set_xticklabels([str(d) for d in table.demos])
        ax.set_ylim(0, 100)
        ax.set_xlabel("# demonstrations")
        ax.set_ylabel(f"average {key} score (%)")
        ax.set_title(f"{name} ({len(tasks)} task{'s' if len(tasks) != 1 else ''})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(table.title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    ckpt.atomic_write_bytes(path, buf.getvalue())


def write_outputs(table: Table, cells: list[dict], out: Path) -> None:
    out = Path(out)
    ckpt.atomic_write_bytes(out / "table.md", markdown_table(table, cells).encode())
    ckpt.atomic_write_bytes(out / "table.csv", csv_table(table, cells).encode())
    ckpt.atomic_write_bytes(out / "cells.csv", cells_csv(cells).encode())
    ckpt.atomic_write_json(out / "cells.json", {"table": table.name, "scale": table.scale, "cells": cells})
    if any(c.get("status") == "done" for c in cells):
        average_plot(table, cells, out / "average.png")


# ----------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    from cliport.cli_util import add_data_root, add_output, command_parser

    p = command_parser("cliport ablate", "Run a table of experiments end to end: generate the missing demos, "
                       "train, validate, test, and write the table (resumable: run it again to continue).",
                       ["cliport ablate ablations/table1_language.yaml --scale small --out results/table1-small"])
    p.add_argument("table", help="table file (ablations/*.yaml)")
    p.add_argument("--scale", default=None, help="a scale from the file's 'scales' block, e.g. small")
    add_output(p, "output folder: a run folder per cell, table.md, table.csv, average.png "
                  "(default: ablate-<name>[-<scale>])", default=None)
    add_data_root(p, "where the demos go and are reused from (default: OUT/data)", default=None)
    p.add_argument("--no-progress", action="store_true")
    from cliport.backends import add_arguments as add_backend_arguments

    add_backend_arguments(p)
    args = p.parse_args(argv)
    try:
        table = load_table(args.table, args.scale)
    except TableError as e:
        print(f"cliport ablate: {e}", file=sys.stderr)
        return 2
    out = Path(args.out or f"ablate-{table.name}" + (f"-{table.scale}" if table.scale else ""))
    cells = run_table(table, out, args.data, progress=not args.no_progress,
                      parallel={"backend": args.backend, "address": args.address, "max_retries": args.max_retries})
    print(markdown_table(table, cells))
    failed = [c for c in cells if c.get("status") == "failed"]
    print(f"results: {out / 'table.md'}, {out / 'table.csv'}, {out / 'average.png'}")
    if failed:
        print(f"{len(failed)} of {len(cells)} cells failed (listed in {out / 'table.md'})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
