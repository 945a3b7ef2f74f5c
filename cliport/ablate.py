"""Tables of experiments: ``cliport ablate ablations/TABLE.yaml [--scale SCALE] [--out DIR]``.

A table file names the rows (methods: a preset, a label, optional spec overrides and a
training task for multi-task rows), the tasks (columns), the demo counts, the seeds, the
training length, the number of evaluation episodes, and the paper's reported score of every
cell (``paper``). A ``scales`` block holds named variants whose keys override the top level:

* ``smoke``: proves the pipeline in minutes; its scores are expected to be near 0 (``small`` is
  an alias kept for old command lines);
* ``cpu``: a table that learns on a 2-core CPU (the CPU training recipe, few tasks and steps);
* ``gpu``: about a day on one GPU;
* ``paper``: the paper's own steps and 100 evaluation episodes (the top level of the file).

A scale's ``description`` is printed in the table's header; ``recipe: cpu`` trains every row with
:data:`cliport.quickstart.CPU_RECIPE` and says so.

Every cell (row x task x demos x seed) goes through the paper's four phases:

1. demos: the train/val/test episodes of the task are generated when missing;
2. train: ``cliport.train.train`` (resumes by itself);
3. val: every saved checkpoint is scored on the val scenes, the best is kept;
4. test: the best validation checkpoint is scored on the test scenes.

A cell is finished when its test summary exists (``RUN/eval/<task>/test/summary.json`` with a
selected checkpoint); finished cells are skipped, so an interrupted table resumes, and
``--tasks``/``--demos`` run part of a table now and the rest later. Cells whose row trains on a
group (``train_task: multi-language-conditioned``) share one run per demo count and seed. Each
cell's wall seconds per phase are kept in ``RUN/ablate-seconds.json``.

Outputs in ``OUT``, written from every finished cell of the table: ``table.md`` (the printed
table: per cell ours with its 95 % interval over the episodes pooled across seeds
(:mod:`cliport.intervals`), the paper's score and the difference, under a header naming the
scale, recipe, episodes and machine), ``cells.csv`` (the same columns), ``table.csv`` (methods as
rows, task x demos as columns, ours and the paper's), ``average.png`` (mean score vs demos per
method, the paper's points as hollow markers), ``curves.png`` (each cell's validation curve) and
``cells.json`` (everything, per seed).
"""
from __future__ import annotations

import copy
import csv
import io
import json
import math
import sys
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from cliport import checkpoint as ckpt
from cliport import train as _train  # noqa: F401  (imports torch._dynamo before any simulator; see train.py)
from cliport.errors import CliportError

__all__ = ["Table", "load_table", "run_table", "write_outputs", "main", "TableError", "table_cells",
           "SCALE_ALIASES", "RECIPES"]

TOP_KEYS = {"name", "title", "description", "rows", "tasks", "demos", "seeds", "train", "eval",
            "data", "overrides", "scales", "split", "paper", "recipe"}
ROW_KEYS = {"label", "preset", "overrides", "train_task", "train", "note", "tasks", "paper", "if_no_pretrained"}
TRAIN_KEYS = {"steps", "batch_size", "save_steps", "amp", "lr"}
EVAL_KEYS = {"val_episodes", "test_episodes", "workers"}
DATA_KEYS = {"train", "val", "test", "workers", "renderer"}
PAPER_KEYS = {"demos", "scores"}

#: Old scale names -> their current names (the alias is accepted with a note).
SCALE_ALIASES = {"small": "smoke"}
#: The scale that means the file's top level (the paper's settings), unless the file defines it.
PAPER_SCALE = "paper"


def _cpu_recipe() -> list[str]:
    from cliport.quickstart import CPU_RECIPE

    return list(CPU_RECIPE)


#: ``recipe:`` names -> the spec overrides every row trains with (and the header names).
RECIPES = {"cpu": _cpu_recipe}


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
    paper: str | None = None  # the paper's row this one is compared with (None: the same label)
    #: overrides used instead of the pretrained weights where they cannot be loaded (offline)
    if_no_pretrained: list[str] | None = None

    @property
    def paper_label(self) -> str:
        return self.paper or self.label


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
    description: str | None = None
    recipe: str | None = None
    #: the paper's reported scores: paper row label -> task -> demos -> score (only reported cells)
    paper: dict = field(default_factory=dict)
    scale_note: str | None = None  # e.g. that an alias was used
    paper_split: str = "test"  # which split the paper's numbers score (the file's top-level split)
    paper_steps: int | None = None  # the paper's training steps (the file's top-level train.steps)
    #: row label -> why its pretrained weights could not be loaded (its if_no_pretrained is in use)
    without_pretrained: dict = field(default_factory=dict)

    def paper_score(self, row: Row, task: str, demos: int) -> float | None:
        return self.paper.get(row.paper_label, {}).get(task, {}).get(demos)

    def row_has(self, row: Row, task: str) -> bool:
        return row.tasks is None or task in row.tasks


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


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_train(train: dict, path: Path, where: str) -> None:
    _check_keys(train, TRAIN_KEYS, path, where)
    if "lr" in train and not (_number(train["lr"]) and train["lr"] > 0):
        raise _err(path, f"{where}.lr", f"expected a positive learning rate, got {train['lr']!r}")


def _paper_scores(raw, path: Path, labels: set[str], tasks: set[str]) -> dict:
    """Check the ``paper`` block of the file's top level; returns label -> task -> demos -> score."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise _err(path, "paper", "expected a mapping with 'demos' and 'scores'")
    _check_keys(raw, PAPER_KEYS, path, "paper")
    demos = raw.get("demos")
    if not isinstance(demos, list) or not demos or not all(isinstance(d, int) and d > 0 for d in demos):
        raise _err(path, "paper.demos", "expected a list of positive demo counts")
    scores = raw.get("scores")
    if not isinstance(scores, dict):
        raise _err(path, "paper.scores", "expected a mapping: row label -> task -> one score per paper.demos")
    out: dict = {}
    for label, per_task in scores.items():
        where = f"paper.scores.{label}"
        if label not in labels:
            raise _err(path, where, f"no row has this label (rows: {', '.join(sorted(labels))})")
        if not isinstance(per_task, dict):
            raise _err(path, where, "expected a mapping: task -> one score per paper.demos")
        for task, values in per_task.items():
            if task not in tasks:
                raise _err(path, f"{where}.{task}", "not a task of this table")
            if not isinstance(values, list) or len(values) != len(demos):
                raise _err(path, f"{where}.{task}", f"expected {len(demos)} scores (one per paper.demos {demos})")
            for d, v in zip(demos, values):
                if v is None:
                    continue
                if not _number(v) or not 0 <= v <= 100:
                    raise _err(path, f"{where}.{task}", f"scores are percentages in [0, 100] or null, got {v!r}")
                out.setdefault(str(label), {}).setdefault(str(task), {})[int(d)] = float(v)
    return out


def _resolve_scale(raw: dict, path: Path, scale: str | None) -> tuple[str | None, dict | None, str | None]:
    """(scale name, its override mapping or None for the top level, a note to print)."""
    if scale is None:
        return None, None, None
    scales = raw.get("scales") or {}
    if not isinstance(scales, dict):
        raise _err(path, "scales", "expected a mapping of scale name -> overrides")
    note = None
    if scale not in scales and scale in SCALE_ALIASES and SCALE_ALIASES[scale] in scales:
        note = f"scale {scale!r} is now called {SCALE_ALIASES[scale]!r}; running {SCALE_ALIASES[scale]!r}"
        scale = SCALE_ALIASES[scale]
    if scale not in scales:
        if scale == PAPER_SCALE:
            return scale, None, None
        have = list(scales) + ([PAPER_SCALE] if PAPER_SCALE not in scales else [])
        raise _err(path, "scales", f"no scale {scale!r} (have {', '.join(have)})")
    override = scales[scale]
    if not isinstance(override, dict):
        raise _err(path, f"scales.{scale}", "expected a mapping")
    _check_keys(override, TOP_KEYS - {"scales", "name", "paper"}, path, f"scales.{scale}")
    return scale, override, note


def load_table(path: str | Path, scale: str | None = None) -> Table:
    """Read and check a table file; ``scale`` selects a ``scales`` entry (``paper``: the top level)."""
    path = Path(path)
    from cliport.io import load_yaml
    from cliport.specs import _yaml_problem

    try:
        raw = load_yaml(path.read_text())
    except OSError as e:
        raise TableError(f"{path}: cannot read ({e.strerror or e})") from None
    except yaml.YAMLError as e:
        raise TableError(f"{path}: not valid YAML{_yaml_problem(e)}") from None
    if not isinstance(raw, dict):
        raise TableError(f"{path}: a table file must hold a mapping")
    _check_keys(raw, TOP_KEYS, path, "top level")
    node = copy.deepcopy(raw)
    scale, override, scale_note = _resolve_scale(raw, path, scale)
    for key, value in (override or {}).items():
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
        _check_train(train, path, f"{where}.train")
        rows.append(Row(label=str(r.get("label", r["preset"])), preset=str(r["preset"]),
                        overrides=_overrides_list(r.get("overrides"), path, f"{where}.overrides"),
                        train_task=r.get("train_task"), train=dict(train),
                        tasks=None if r.get("tasks") is None else [str(t) for t in r["tasks"]],
                        paper=None if r.get("paper") is None else str(r["paper"]),
                        if_no_pretrained=None if r.get("if_no_pretrained") is None else _overrides_list(
                            r["if_no_pretrained"], path, f"{where}.if_no_pretrained")))
    labels = [r.label for r in rows]
    if len(set(labels)) != len(labels):
        raise _err(path, "rows", "row labels must be unique")
    train = dict(node.get("train") or {})
    _check_train(train, path, "train")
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
    renderer = data.get("renderer")
    if renderer is not None:
        from cliport.envs import RENDERERS

        if renderer not in RENDERERS:
            raise _err(path, "data.renderer" if scale is None else f"scales.{scale}.data.renderer",
                       f"expected one of {', '.join(RENDERERS)} (default: tiny, the original's images), got {renderer!r}")
    data.setdefault("train", max(demos))
    data.setdefault("val", ev["val_episodes"])
    data.setdefault("test", ev["test_episodes"])
    split = node.get("split", "test")
    if split not in ("val", "test"):
        raise _err(path, "split", "expected val or test (which split the table reports)")
    recipe = node.get("recipe")
    if recipe is not None and recipe not in RECIPES:
        raise _err(path, "recipe" if scale is None else f"scales.{scale}.recipe",
                   f"unknown recipe {recipe!r} (have {', '.join(RECIPES)})")
    # The paper's numbers belong to the file's own (paper-scale) rows and tasks; a scale's rows
    # find theirs through their label or their 'paper' field.
    top_labels = {str(r.get("label", r.get("preset"))) for r in raw.get("rows") or [] if isinstance(r, dict)}
    paper = _paper_scores(raw.get("paper"), path, top_labels, {str(t) for t in raw.get("tasks") or []})
    for i, row in enumerate(rows):
        if row.paper is not None and row.paper not in top_labels:
            raise _err(path, f"rows[{i}].paper", f"no row of the paper's table has the label {row.paper!r}")
    # A scale says what it is in its own words; the top level's description is the paper scale's.
    description = raw.get("description") if override is None else override.get("description")
    return Table(name=str(node.get("name", path.stem)), title=str(node.get("title", path.stem)),
                 rows=rows, tasks=[str(t) for t in node["tasks"]], demos=list(demos), seeds=list(seeds),
                 train=train, eval=ev, data=data, overrides=_overrides_list(node.get("overrides"), path, "overrides"),
                 source=path, scale=scale, split=split,
                 description=None if description is None else " ".join(str(description).split()),
                 recipe=recipe, paper=paper, scale_note=scale_note, paper_split=str(raw.get("split", "test")),
                 paper_steps=(raw.get("train") or {}).get("steps"))


def cell_overrides(table: Table, row: Row) -> list[str]:
    """The spec overrides a row's cells train with: the recipe's, the table's, the row's (and the
    row's ``if_no_pretrained`` where :func:`check_pretrained` found its weights missing)."""
    recipe = RECIPES[table.recipe]() if table.recipe else []
    fallback = row.if_no_pretrained if row.label in table.without_pretrained else []
    return recipe + table.overrides + row.overrides + list(fallback or [])


def _probe_pretrained(preset: str, overrides: list[str]) -> None:
    """Build the row's policy once: raises WeightsNotFoundError when a pretrained file is neither
    cached nor downloadable. The frozen encoders stay in the process's shared copy for training."""
    import gc

    import cliport

    policy = cliport.create_policy(preset, overrides)
    del policy
    gc.collect()


def check_pretrained(table: Table, probe=_probe_pretrained) -> dict:
    """For each row with ``if_no_pretrained``: can its pretrained weights be loaded here? Rows whose
    weights cannot (no cache and no network) train with their ``if_no_pretrained`` overrides, in
    run folders of their own, and the table's header says so. Returns ``table.without_pretrained``."""
    from cliport.encoders import WeightsNotFoundError

    for row in table.rows:
        if row.if_no_pretrained is None or row.label in table.without_pretrained:
            continue
        try:
            probe(row.preset, cell_overrides(table, row))
        except WeightsNotFoundError as e:
            table.without_pretrained[row.label] = str(e).split(":")[0]
            print(f"cliport ablate: {row.label}: pretrained weights not available here ({e}); this row trains with "
                  f"{' '.join(row.if_no_pretrained)} instead", file=sys.stderr, flush=True)
    return table.without_pretrained


# ----------------------------------------------------------------------------- running


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text)


#: The run-folder suffix of a row trained with its ``if_no_pretrained`` overrides.
NO_PRETRAINED_SUFFIX = "-no-pretrained"


def run_dir_for(out: Path, row: Row, task: str, demos: int, seed: int, pretrained: bool = True) -> Path:
    label = _slug(row.label) + ("" if pretrained else NO_PRETRAINED_SUFFIX)
    return out / "runs" / label / f"{train_task_for(row, task)}-n{demos}-s{seed}"


def _run_dir(table: Table, out: Path, row: Row, task: str, demos: int, seed: int) -> Path:
    return run_dir_for(out, row, task, demos, seed, pretrained=row.label not in table.without_pretrained)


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
                  progress: bool = True, renderer: str | None = None) -> None:
    from cliport import data

    have = 0
    try:
        have = len(data.seeds(data_dir, task, split))
    except (FileNotFoundError, ValueError):
        have = 0
    if have < n:
        print(f"[demos] {task} {split}: {have} stored, generating up to {n}", flush=True)
        options = {"renderer": renderer} if renderer is not None else None
        data.generate(task, split, n, data_dir, workers=workers, progress=progress, env_options=options,
                      **(parallel or {}))


def _cell_finished(run: Path, task: str) -> bool:
    from cliport.evaluate import summary_path

    p = summary_path(run, task, "test")
    if not p.is_file():
        return False
    try:
        return "selected" in json.loads(p.read_text())
    except json.JSONDecodeError:
        return False


#: Wall seconds of each phase of a cell, summed over the invocations that ran it (in its run folder).
TIMING_FILE = "ablate-seconds.json"


class _PhaseTimer:
    """Adds the wall time since the previous lap to a phase's total in ``path`` (atomically), so a
    cell resumed over several invocations reports the time all of them spent on it; it also
    records the machine that ran each phase."""

    def __init__(self, path: Path):
        import time

        self.path, self._clock = path, time.perf_counter
        self._last = self._clock()

    def load(self) -> tuple[dict, list[str]]:
        """(seconds per phase, the machines that ran them) as recorded so far."""
        if not self.path.is_file():
            return {}, []
        raw = ckpt.read_json(self.path)
        return {k: float(v) for k, v in raw.items() if k != "machines"}, list(raw.get("machines", []))

    def lap(self, phase: str) -> None:
        from cliport.machine import machine_description

        now = self._clock()
        totals, machines = self.load()
        totals[phase] = totals.get(phase, 0.0) + (now - self._last)
        self._last = now
        if (here := machine_description()) not in machines:
            machines.append(here)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        ckpt.atomic_write_json(self.path, {**totals, "machines": machines})


def _episode_scores(run: Path, task: str, split: str, step: int) -> list[float]:
    from cliport.evaluate import result_path

    return [float(e["score"]) for e in ckpt.read_json(result_path(run, task, split, step))["episodes"]]


def _train_renderer(run: Path) -> str | None:
    """The renderer recorded in the manifest of the data a run trained on (None: not recorded)."""
    from cliport import data

    info = ckpt.read_json(run / "run.json")
    if not info.get("data_dir"):
        return None
    folder = data.dataset_dir(info["data_dir"], info["task"], "train")
    if not (folder / "manifest.json").is_file():
        return None
    return data.load_manifest(folder).get("renderer")


def finished_record(table: Table, row: Row, task: str, demos: int, seed: int, out: Path) -> dict | None:
    """The record of a finished cell, read from its run folder (None when it is not finished)."""
    from cliport import evaluate as ev

    run = _run_dir(table, out, row, task, demos, seed)
    if not _cell_finished(run, task):
        return None
    val = ckpt.read_json(ev.summary_path(run, task, "val"))
    test = ckpt.read_json(ev.summary_path(run, task, "test"))
    best, selected = int(val["best"]["step"]), int(test["selected"]["step"])
    seconds, machines = _PhaseTimer(run / TIMING_FILE).load()
    return {"row": row.label, "preset": row.preset, "task": task, "demos": demos, "seed": seed,
            "run": str(run.relative_to(out)), "status": "done", "best_step": best,
            "val": float(val["best"]["score"]), "test": float(test["selected"]["score"]),
            "scores": {"val": _episode_scores(run, task, "val", best),
                       "test": _episode_scores(run, task, "test", selected)},
            "val_curve": {str(k): float(v) for k, v in sorted(val.get("scores", {}).items(), key=lambda kv: int(kv[0]))},
            "seconds": seconds, "machines": machines,
            "pretrained": row.label not in table.without_pretrained, "renderer": _train_renderer(run)}


def run_cell(table: Table, row: Row, task: str, demos: int, seed: int, out: Path, data_dir: Path,
             progress: bool = True, parallel: dict | None = None) -> dict:
    """All four phases of one cell; returns its record. ``parallel`` (``backend``, ``address``,
    ``max_retries``) says where demo generation and evaluation run (:mod:`cliport.backends`)."""
    parallel = dict(parallel or {})
    from cliport import evaluate as ev
    from cliport import train as tr

    run = _run_dir(table, out, row, task, demos, seed)
    available = _available_tasks()
    train_task = train_task_for(row, task)
    if available is not None and task not in available:
        raise RuntimeError(f"task not available: {task!r} is not a task of this simulator "
                           f"(see `cliport tasks`)")
    timing = _PhaseTimer(run / TIMING_FILE)
    if not _cell_finished(run, task):
        workers = int(table.data.get("workers", 1))
        renderer = table.data.get("renderer")
        for t in _group_tasks(train_task, "train"):
            if available is not None and t not in available:
                raise RuntimeError(f"task not available: {t!r} (in {train_task!r}) is not a task of this simulator")
            _ensure_demos(data_dir, t, "train", max(int(table.data["train"]), demos), workers, parallel, progress,
                          renderer)
        _ensure_demos(data_dir, task, "val", int(table.data["val"]), workers, parallel, progress, renderer)
        _ensure_demos(data_dir, task, "test", int(table.data["test"]), workers, parallel, progress, renderer)
        settings = {**table.train, **row.train}
        timing.lap("demos")
        tr.train(row.preset, train_task, demos, int(settings["steps"]), run,
                 batch_size=int(settings.get("batch_size", 1)), overrides=cell_overrides(table, row),
                 data_dir=data_dir, seed=seed, save_steps=settings.get("save_steps"),
                 amp=settings.get("amp"), lr=float(settings.get("lr", tr.LR)), progress=progress)
        timing.lap("train")
        ev.evaluate(run, task, "val", int(table.eval["val_episodes"]), "all", data_dir=data_dir,
                    workers=int(table.eval.get("workers", 1)), progress=progress, **parallel)
        timing.lap("val")
        ev.evaluate(run, task, "test", int(table.eval["test_episodes"]), "best", data_dir=data_dir,
                    workers=int(table.eval.get("workers", 1)), progress=progress, **parallel)
        timing.lap("test")
    return finished_record(table, row, task, demos, seed, out)


def table_cells(table: Table) -> list[tuple[Row, str, int, int]]:
    """Every (row, task, demos, seed) of the table, in the order they run and print."""
    return [(row, task, demos, seed) for row in table.rows for task in table.tasks if table.row_has(row, task)
            for demos in table.demos for seed in table.seeds]


def run_table(table: Table, out: str | Path, data_dir: str | Path | None = None,
              progress: bool = True, parallel: dict | None = None, tasks: list[str] | None = None,
              demos: list[int] | None = None) -> list[dict]:
    """Run (or resume) the cells, then write the outputs; returns a record for every cell of the
    table. ``tasks`` and ``demos`` run only those columns now; the other cells are reported as
    they stand (finished ones with their scores, the rest as not run)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = Path(data_dir) if data_dir is not None else out / "data"
    for name, chosen, have in (("--tasks", tasks, table.tasks), ("--demos", demos, table.demos)):
        unknown = sorted(set(chosen or []) - set(have), key=str)
        if unknown:
            raise TableError(f"{table.source}: {name}: {', '.join(map(str, unknown))} not in the table "
                             f"(it has {', '.join(map(str, have))})")
    every = table_cells(table)
    todo = [c for c in every if (tasks is None or c[1] in tasks) and (demos is None or c[2] in demos)]
    if todo:
        check_pretrained(table)
    else:  # nothing to run: report the folders that exist
        for row in table.rows:
            if row.if_no_pretrained is not None and row.label not in table.without_pretrained:
                fallback = out / "runs" / (_slug(row.label) + NO_PRETRAINED_SUFFIX)
                if fallback.is_dir() and not (out / "runs" / _slug(row.label)).is_dir():
                    table.without_pretrained[row.label] = f"as its run folders {fallback.relative_to(out)} record"
    records: dict[tuple, dict] = {}

    def report() -> list[dict]:
        cells = []
        for row, task, d, seed in every:
            key = (row.label, task, d, seed)
            rec = records.get(key)
            if rec is None and (rec := finished_record(table, row, task, d, seed, out)) is not None:
                records[key] = rec  # a finished cell is read from its folder once
            cells.append(rec or {"row": row.label, "preset": row.preset, "task": task, "demos": d,
                                 "seed": seed, "status": "not run"})
        write_outputs(table, cells, out)
        return cells

    for i, (row, task, d, seed) in enumerate(todo, 1):
        print(f"[{i}/{len(todo)}] {row.label} | {task} | {d} demos | seed {seed}", flush=True)
        try:
            records[(row.label, task, d, seed)] = run_cell(table, row, task, d, seed, out, data_dir, progress,
                                                           parallel)
        except Exception as e:  # a failed cell is recorded and reported, never hidden
            msg = f"{type(e).__name__}: {e}"
            print(f"  FAILED: {msg}", file=sys.stderr, flush=True)
            if not isinstance(e, RuntimeError) or "task not available" not in str(e):
                traceback.print_exc()
            records[(row.label, task, d, seed)] = {"row": row.label, "preset": row.preset, "task": task,
                                                   "demos": d, "seed": seed, "status": "failed", "error": msg}
        report()
    return report()


# ----------------------------------------------------------------------------- outputs


@dataclass
class CellSummary:
    """One printed cell: a row x task x demos, its seeds pooled."""
    row: Row
    task: str
    demos: int
    status: str  # done, partial (some seeds done), not run, failed, n/a (the row has no such column)
    interval: object = None  # cliport.intervals.ScoreInterval of the reported split
    paper: float | None = None
    seeds_done: int = 0
    errors: list[str] = field(default_factory=list)

    @property
    def difference(self) -> float | None:
        if self.interval is None or self.paper is None:
            return None
        return self.interval.mean - self.paper


def summarize(table: Table, cells: list[dict], key: str | None = None) -> list[CellSummary]:
    """The printed cells of ``table`` from the per-seed records ``cells`` (``key``: val or test)."""
    from cliport.intervals import pooled_interval

    key = key or table.split
    out = []
    for row in table.rows:
        for task in table.tasks:
            for d in table.demos:
                paper = table.paper_score(row, task, d)
                if not table.row_has(row, task):
                    out.append(CellSummary(row, task, d, "n/a", paper=paper))
                    continue
                mine = [c for c in cells if c["row"] == row.label and c["task"] == task and c["demos"] == d]
                done = [c for c in mine if c.get("status") == "done"]
                errors = [c["error"] for c in mine if c.get("status") == "failed"]
                if not done:
                    status = "failed" if errors else "not run"
                    out.append(CellSummary(row, task, d, status, paper=paper, errors=errors))
                    continue
                per_seed = [c["scores"][key] if "scores" in c else [c[key]] for c in done]
                status = "done" if len(done) == len(table.seeds) else "partial"
                out.append(CellSummary(row, task, d, status, pooled_interval(per_seed), paper, len(done), errors))
    return out


COLUMNS = ["method", "task", "demos", "ours", "ci_low", "ci_high", "interval", "episodes", "seeds", "seed_sd",
           "paper", "difference", "status"]
HEADINGS = {"method": "Method", "task": "Task", "demos": "Demos", "ours": "Ours",
            "interval": "95 % interval", "episodes": "Episodes", "seeds": "Seeds", "seed_sd": "Seed s.d.",
            "paper": "Paper", "difference": "Ours − paper"}
PRINTED = ["method", "task", "demos", "ours", "interval", "episodes", "seeds", "seed_sd", "paper", "difference"]


def _f(value, digits: int = 1, sign: bool = False) -> str:
    if value is None:
        return ""
    return f"{value:+.{digits}f}" if sign else f"{value:.{digits}f}"


def cell_columns(c: CellSummary) -> dict:
    """A printed cell's values, as strings, under :data:`COLUMNS`."""
    iv = c.interval
    ours = _f(iv.mean) if iv is not None else {"n/a": "–"}.get(c.status, c.status)
    return {"method": c.row.label, "task": c.task, "demos": str(c.demos), "ours": ours,
            "ci_low": _f(iv.low) if iv else "", "ci_high": _f(iv.high) if iv else "",
            "interval": f"[{iv.low:.1f}, {iv.high:.1f}] {iv.method}" if iv else "",
            "episodes": str(iv.episodes) if iv else "", "seeds": str(c.seeds_done) if iv else "",
            "seed_sd": _f(iv.seed_std) if iv is not None and iv.seed_std is not None else "",
            "paper": _f(c.paper), "difference": _f(c.difference, sign=True), "status": c.status}


def _phase_minutes(cells: list[dict]) -> dict:
    """Minutes per phase over the finished cells. Cells that share a run folder (a row trained
    once on ``train_task`` and scored on several tasks) share its timing file, which holds all
    of their phases: it is counted once."""
    totals: dict = {}
    seen: set = set()
    for c in cells:
        if c.get("run") is not None:
            if c["run"] in seen:
                continue
            seen.add(c["run"])
        for phase, sec in (c.get("seconds") or {}).items():
            totals[phase] = totals.get(phase, 0.0) + sec
    return {k: v / 60 for k, v in totals.items()}


def header_lines(table: Table, cells: list[dict], key: str | None = None) -> list[str]:
    """What a reader needs to read the numbers: scale, recipe, episodes, machine, time."""
    from cliport.machine import machine_description

    key = key or table.split
    scale = table.scale or PAPER_SCALE
    lines = [f"Source: `{table.source.name}`, scale `{scale}`"
             + (f" ({table.scale_note})" if table.scale_note else "") + "."]
    if table.description:
        lines.append(f"Scale: {table.description}")
    if table.recipe:
        lines.append(f"Recipe: `{table.recipe}`, not the paper's numerics: every row trains with "
                     + ", ".join(f"`{o}`" for o in RECIPES[table.recipe]()) + ".")
    else:
        lines.append("Recipe: the paper's (each preset's own numerics).")
    steps = table.train["steps"]
    saves = table.train.get("save_steps")
    lr = table.train.get("lr")
    lines.append(f"Training: {steps} steps at batch {table.train.get('batch_size', 1)}"
                 + (f", Adam's learning rate {lr:g} (the paper's: 1e-4)" if lr is not None else "")
                 + (f", checkpoints at steps {', '.join(map(str, saves))}" if saves else "")
                 + f"; seeds {', '.join(map(str, table.seeds))}.")
    if key == "test":
        lines.append(f"Scores: test success, mean % over {table.eval['test_episodes']} test episodes per cell and "
                     f"seed, of the checkpoint with the best mean over {table.eval['val_episodes']} val episodes.")
    else:
        lines.append(f"Scores: validation success of the best checkpoint, mean % over {table.eval['val_episodes']} "
                     "val episodes per cell and seed (the best of several checkpoints: biased upwards).")
    lines.append("95 % interval over the episodes pooled across seeds: Wilson where every episode scores 0 or 100, "
                 "bootstrap (BCa) where the task gives partial credit; seed s.d. is the spread of the per-seed "
                 "means (3 or more seeds).")
    if table.paper:
        steps = f" after {table.paper_steps} steps (single-task rows)" if table.paper_steps else ""
        lines.append(f"Paper: the paper's reported {'validation' if table.paper_split == 'val' else 'test'} "
                     f"score{steps}, over 100 episodes; ours − paper is the difference.")
    for label, why in table.without_pretrained.items():
        row = next(r for r in table.rows if r.label == label)
        lines.append(f"**{label}: without pretrained weights** ({why}; trained with "
                     + ", ".join(f"`{o}`" for o in row.if_no_pretrained or []) + "). Its encoders are random and "
                     "frozen: this row tests the architecture, not the pretrained model's semantics.")
    renderers = sorted({c["renderer"] for c in cells if c.get("renderer")})
    if renderers:
        lines.append(f"Renderer of the demos and evaluation scenes: {', '.join(renderers)}"
                     + (" (EGL's shading differs from TinyRenderer's, which made the original benchmark's images; "
                        "docs/deviations.md)" if "egl" in renderers else "") + ".")
    machines = sorted({m for c in cells for m in c.get("machines", [])})
    lines.append(f"Machine: {'; '.join(machines) if machines else machine_description()}.")
    minutes = _phase_minutes(cells)
    total = sum(minutes.values())
    if total > 0:
        evals = minutes.get("val", 0.0) + minutes.get("test", 0.0)
        lines.append(f"Time (wall, summed over the finished cells): {total:.0f} min: "
                     + ", ".join(f"{k} {v:.1f}" for k, v in minutes.items())
                     + f" min; evaluation (val + test) {100 * evals / total:.0f} % of it.")
    return lines


def markdown_table(table: Table, cells: list[dict], key: str | None = None) -> str:
    key = key or table.split
    lines = [f"# {table.title}", ""]
    for line in header_lines(table, cells, key):
        lines.extend([line, ""])
    lines.append("| " + " | ".join(HEADINGS[c] for c in PRINTED) + " |")
    lines.append("|" + "|".join(["---", "---"] + ["---:"] * (len(PRINTED) - 2)) + "|")
    for c in summarize(table, cells, key):
        if c.status == "n/a":
            continue
        values = cell_columns(c)
        lines.append("| " + " | ".join(values[k] for k in PRINTED) + " |")
    lines.append("")
    failed = [c for c in cells if c.get("status") == "failed"]
    if failed:
        lines.append("Failed cells:")
        lines.append("")
        for c in failed:
            lines.append(f"- {c['row']} | {c['task']} | {c['demos']} demos | seed {c['seed']}: {c['error']}")
        lines.append("")
    return "\n".join(lines)


def cells_csv(table: Table, cells: list[dict], key: str | None = None) -> str:
    """The printed table's columns, one line per cell (seeds pooled), bounds as numbers."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for c in summarize(table, cells, key):
        if c.status != "n/a":
            w.writerow(cell_columns(c))
    return buf.getvalue()


def csv_table(table: Table, cells: list[dict], key: str | None = None) -> str:
    """Methods as rows, task x demos as columns (the paper's layout): ours, then the paper's."""
    summary = {(c.row.label, c.task, c.demos): c for c in summarize(table, cells, key)}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method"] + [t for t in table.tasks for _ in table.demos])
    w.writerow(["demos"] + [d for _ in table.tasks for d in table.demos])
    for row in table.rows:
        w.writerow([row.label] + [_f(summary[(row.label, t, d)].interval.mean, 2)
                                  if summary[(row.label, t, d)].interval else ""
                                  for t in table.tasks for d in table.demos])
    for row in table.rows:
        w.writerow([f"{row.label} (paper)"] + [_f(table.paper_score(row, t, d), 1) if table.row_has(row, t) else ""
                                               for t in table.tasks for d in table.demos])
    return buf.getvalue()


def average_plot(table: Table, cells: list[dict], path: Path, key: str | None = None) -> None:
    """Mean score over tasks vs demos, one line per method, the paper's means as hollow markers;
    seen and unseen tasks in separate panels when the table has both (the paper's average plot).
    A point is drawn only when every task of the panel that the row covers has a score."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    key = key or table.split
    summary = {(c.row.label, c.task, c.demos): c for c in summarize(table, cells, key)}
    groups = {"seen": [t for t in table.tasks if "unseen" not in t],
              "unseen": [t for t in table.tasks if "unseen" in t]}
    groups = {k: v for k, v in groups.items() if v}
    if list(groups) == ["seen"]:  # no seen/unseen variants: one panel of every task
        groups = {"all": groups["seen"]}
    fig = Figure(figsize=(max(6.5, 5.5 * len(groups)), 4.4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(groups), squeeze=False)
    for ax, (name, tasks) in zip(axes[0], groups.items()):
        for i, row in enumerate(table.rows):
            colour = f"C{i % 10}"
            covered = [t for t in tasks if table.row_has(row, t)]
            xs, ys, px, py = [], [], [], []
            for d in table.demos:
                means = [s.interval.mean for t in covered if (s := summary[(row.label, t, d)]).interval]
                if covered and len(means) == len(covered):
                    xs.append(d)
                    ys.append(float(np.mean(means)))
                paper = [table.paper_score(row, t, d) for t in covered]
                if covered and all(p is not None for p in paper):
                    px.append(d)
                    py.append(float(np.mean(paper)))
            if xs:
                ax.plot(xs, ys, marker="o", color=colour, label=f"{row.label} (ours)")
            if px:
                ax.plot(px, py, linestyle=":", marker="o", markerfacecolor="none", color=colour,
                        label=f"{row.label} (paper)")
        if len(table.demos) > 1 and max(table.demos) / min(table.demos) >= 10:
            ax.set_xscale("log")
        ax.set_xticks(table.demos)
        ax.set_xticklabels([str(d) for d in table.demos])
        ax.set_ylim(0, 100)
        ax.set_xlabel("# demonstrations")
        ax.set_ylabel(f"average {key} score (%)")
        ax.set_title(f"{name} ({len(tasks)} task{'s' if len(tasks) != 1 else ''})")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    import textwrap

    fig.suptitle("\n".join(textwrap.wrap(f"{table.title}, scale {table.scale or PAPER_SCALE}; hollow markers: "
                                          "the paper", 90)), fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    ckpt.atomic_write_bytes(path, buf.getvalue())


def curves_plot(table: Table, cells: list[dict], path: Path) -> bool:
    """Each finished cell's validation curve (mean val score per saved checkpoint), one panel per
    task, with the selected checkpoint's test score as a cross and the paper's score as a dotted
    line: what a cell learned, and by when. Returns False when no cell has a curve."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    done = [c for c in cells if c.get("status") == "done" and c.get("val_curve")]
    tasks = [t for t in table.tasks if any(c["task"] == t for c in done)]
    if not tasks:
        return False
    fig = Figure(figsize=(max(6.5, 4.2 * len(tasks)), 3.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(tasks), squeeze=False)[0]
    rows = {r.label: r for r in table.rows}
    for ax, task in zip(axes, tasks):
        for i, c in enumerate(x for x in done if x["task"] == task):
            steps = [int(k) for k in c["val_curve"]]
            colour = f"C{i % 10}"
            label = f"{c['row']}, {c['demos']} demos" + (f", seed {c['seed']}" if len(table.seeds) > 1 else "")
            ax.plot(steps, list(c["val_curve"].values()), marker="o", color=colour, label=label)
            ax.plot([c["best_step"]], [c["test"]], marker="x", markersize=9, color=colour, linestyle="none")
            paper = table.paper_score(rows[c["row"]], task, c["demos"]) if c["row"] in rows else None
            if paper is not None:
                ax.axhline(paper, color=colour, linestyle=":", linewidth=1)
        ax.set_ylim(-2, 102)
        ax.set_xlabel("training step")
        ax.set_ylabel("score (%)")
        ax.set_title(task, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{table.name}, scale {table.scale or PAPER_SCALE}: val score by step ({table.eval['val_episodes']} "
                 f"episodes a point), x: test score of the selected step, dotted: the paper", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    ckpt.atomic_write_bytes(path, buf.getvalue())
    return True


def write_outputs(table: Table, cells: list[dict], out: Path) -> None:
    out = Path(out)
    ckpt.atomic_write_bytes(out / "table.md", markdown_table(table, cells).encode())
    ckpt.atomic_write_bytes(out / "table.csv", csv_table(table, cells).encode())
    ckpt.atomic_write_bytes(out / "cells.csv", cells_csv(table, cells).encode())
    ckpt.atomic_write_json(out / "cells.json", {"table": table.name, "scale": table.scale, "cells": cells})
    if any(c.get("status") == "done" for c in cells) or table.paper:
        average_plot(table, cells, out / "average.png")
    curves_plot(table, cells, out / "curves.png")


# ----------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    from cliport.cli_util import add_data_root, add_output, command_parser

    p = command_parser("cliport ablate", "Run a table of experiments end to end: generate the missing demos, "
                       "train, validate, test, and write the table beside the paper's numbers (resumable: run "
                       "it again to continue).",
                       ["cliport ablate ablations/demo_conditioned.yaml --scale cpu --out results/demo-cpu",
                        "cliport ablate ablations/table1_language.yaml --scale smoke --out results/table1-smoke"])
    p.add_argument("table", help="table file (ablations/*.yaml)")
    p.add_argument("--scale", default=None,
                   help="a scale from the file's 'scales' block: smoke, cpu, gpu, or paper (the file's top level, "
                        "the default)")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="run only these columns now")
    p.add_argument("--demos", nargs="+", type=int, default=None, metavar="N",
                   help="run only these demo counts now")
    p.add_argument("--report", action="store_true",
                   help="run nothing: write and print the table from the cells finished so far")
    add_output(p, "output folder: a run folder per cell, table.md, cells.csv, table.csv, average.png "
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
    if table.scale_note:
        print(f"cliport ablate: note: {table.scale_note}", file=sys.stderr)
    if table.description:
        print(f"scale {table.scale}: {table.description}", flush=True)
    out = Path(args.out or f"ablate-{table.name}" + (f"-{table.scale}" if table.scale else ""))
    try:
        cells = run_table(table, out, args.data, progress=not args.no_progress,
                          parallel={"backend": args.backend, "address": args.address, "max_retries": args.max_retries},
                          tasks=args.tasks, demos=[] if args.report else args.demos)
    except TableError as e:
        print(f"cliport ablate: {e}", file=sys.stderr)
        return 2
    print(markdown_table(table, cells))
    failed = [c for c in cells if c.get("status") == "failed"]
    print(f"results: {out / 'table.md'}, {out / 'cells.csv'}, {out / 'table.csv'}, {out / 'average.png'}")
    if failed:
        print(f"{len(failed)} of {len(cells)} cells failed (listed in {out / 'table.md'})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
