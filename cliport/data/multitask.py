"""Multi-task datasets: a uniform task, then a sample of *that* task.

The paper's groups (its appendix; ``RavensMultiTaskDataset`` in the original code):

* ``multi-language-conditioned``: the 10 language tasks (train folders of the unseen variants,
  which hold seen attributes only); val/test on all 18 seen and unseen language tasks.
* ``multi-attr-<task>``: train on the ``-full`` variants of the other tasks plus the seen
  variant of the held-out task (for the Google-object tasks, the seen variant of the *other*
  Google task; none for align-rope and packing-shapes); val/test on the held-out unseen task.
* ``multi-demo-conditioned``: the 10 Ravens tasks; ``multi-all``: those plus the language tasks.
"""
from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np
from torch.utils.data import Dataset

from cliport.data.cache import EpisodeCache
from cliport.data.dataset import DEFAULT_CACHE_BYTES, DemoDataset, sample_rng
from cliport.data.demos import dataset_dir

__all__ = [
    "DEMO_CONDITIONED_TASKS",
    "LANGUAGE_TASKS",
    "LANGUAGE_TRAIN_TASKS",
    "ATTR_HELD_OUT_TASKS",
    "GROUPS",
    "group_tasks",
    "is_group",
    "attr_train_task",
    "MultiTaskDataset",
]

DEMO_CONDITIONED_TASKS = (
    "align-box-corner",
    "assembling-kits",
    "block-insertion",
    "manipulating-rope",
    "packing-boxes",
    "palletizing-boxes",
    "place-red-in-green",
    "stack-block-pyramid",
    "sweeping-piles",
    "towers-of-hanoi",
)

# Tasks with seen/unseen colour splits and a -full variant.
_COLOR_TASKS = (
    "assembling-kits-seq",
    "packing-boxes-pairs",
    "put-block-in-bowl",
    "stack-block-pyramid-seq",
    "separating-piles",
    "towers-of-hanoi-seq",
)
_GOOGLE = ("packing-google-objects-seq", "packing-google-objects-group")


def _google(kind: str, which: str) -> str:
    return f"packing-{kind}-google-objects-{which}"


LANGUAGE_TASKS = (
    "align-rope",
    "assembling-kits-seq-seen-colors",
    "assembling-kits-seq-unseen-colors",
    "packing-shapes",
    "packing-boxes-pairs-seen-colors",
    "packing-boxes-pairs-unseen-colors",
    "packing-seen-google-objects-seq",
    "packing-unseen-google-objects-seq",
    "packing-seen-google-objects-group",
    "packing-unseen-google-objects-group",
    "put-block-in-bowl-seen-colors",
    "put-block-in-bowl-unseen-colors",
    "stack-block-pyramid-seq-seen-colors",
    "stack-block-pyramid-seq-unseen-colors",
    "separating-piles-seen-colors",
    "separating-piles-unseen-colors",
    "towers-of-hanoi-seq-seen-colors",
    "towers-of-hanoi-seq-unseen-colors",
)

LANGUAGE_TRAIN_TASKS = (
    "align-rope",
    "assembling-kits-seq-unseen-colors",
    "packing-boxes-pairs-unseen-colors",
    "packing-shapes",
    "packing-unseen-google-objects-seq",
    "packing-unseen-google-objects-group",
    "put-block-in-bowl-unseen-colors",
    "stack-block-pyramid-seq-unseen-colors",
    "separating-piles-unseen-colors",
    "towers-of-hanoi-seq-unseen-colors",
)

#: The tasks a multi-attr row holds out (``multi-attr-TASK``): the unseen task of each of the ten
#: language-conditioned families, the same ten the multi-task group trains on.
ATTR_HELD_OUT_TASKS = LANGUAGE_TRAIN_TASKS


def _attr_group(held_out: str) -> dict[str, Any]:
    train: list[str] = []
    attr: str | None = None
    for base in ("align-rope", *_COLOR_TASKS[:2], "packing-shapes", *_GOOGLE, *_COLOR_TASKS[2:]):
        if base in _COLOR_TASKS:
            if held_out == f"{base}-unseen-colors":
                attr = f"{base}-seen-colors"
                train.append(attr)
            else:
                train.append(f"{base}-full")
        elif base in _GOOGLE:
            which = base.rsplit("-", 1)[1]
            if held_out.startswith("packing-unseen-google-objects-"):
                held_which = held_out.rsplit("-", 1)[1]
                if which != held_which:
                    attr = _google("seen", which)
                    train.append(attr)
            else:
                train.append(_google("seen", which))
        elif base != held_out:
            train.append(base)
    return {"train": train, "val": [held_out], "test": [held_out], "attr_train_task": attr}


def _build_groups() -> dict[str, dict[str, Any]]:
    groups: dict[str, dict[str, Any]] = {
        "multi-language-conditioned": {
            "train": list(LANGUAGE_TRAIN_TASKS),
            "val": list(LANGUAGE_TASKS),
            "test": list(LANGUAGE_TASKS),
            "attr_train_task": None,
        },
        "multi-demo-conditioned": {
            "train": list(DEMO_CONDITIONED_TASKS),
            "val": list(DEMO_CONDITIONED_TASKS),
            "test": list(DEMO_CONDITIONED_TASKS),
            "attr_train_task": None,
        },
        "multi-all": {
            "train": [*DEMO_CONDITIONED_TASKS, *LANGUAGE_TRAIN_TASKS],
            "val": [*DEMO_CONDITIONED_TASKS, *LANGUAGE_TASKS],
            "test": [*DEMO_CONDITIONED_TASKS, *LANGUAGE_TASKS],
            "attr_train_task": None,
        },
    }
    for task in ATTR_HELD_OUT_TASKS:
        groups[f"multi-attr-{task}"] = _attr_group(task)
    return groups


#: group name -> {"train": [...], "val": [...], "test": [...], "attr_train_task": str | None}
GROUPS: dict[str, dict[str, Any]] = _build_groups()


def _group(name: str) -> dict[str, Any]:
    if name not in GROUPS:
        import difflib

        hint = difflib.get_close_matches(name, list(GROUPS), n=1)
        raise KeyError(f"unknown multi-task group {name!r}" + (f"; did you mean {hint[0]!r}?" if hint else f"; known: {sorted(GROUPS)}"))
    return GROUPS[name]


def is_group(name: str) -> bool:
    """Whether ``name`` names a multi-task group (``multi-...``) rather than a single task."""
    return name.startswith("multi-")


def group_tasks(name: str, split: str) -> list[str]:
    """The tasks of multi-task group ``name`` for ``split`` (train, val or test); a single
    task's name gives ``[name]``. An unknown ``multi-...`` name raises ``KeyError``."""
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be train, val or test, got {split!r}")
    if not is_group(name):
        return [name]
    return list(_group(name)[split])


def attr_train_task(name: str) -> str | None:
    return _group(name)["attr_train_task"]


class MultiTaskDataset(Dataset):
    """Draws a task (uniformly, or by ``weights``), then a sample of that same task.

    ``datasets`` maps task names to :class:`DemoDataset`. Sample ``idx`` is drawn from
    ``default_rng([seed, epoch, idx])``: reproducible with any number of workers.
    """

    def __init__(
        self,
        datasets: dict[str, DemoDataset],
        *,
        weights: dict[str, float] | Sequence[float] | None = None,
        seed: int = 0,
        length: int | None = None,
        with_task: bool = False,
    ):
        if not datasets:
            raise ValueError("a multi-task dataset needs at least one task")
        self.tasks = list(datasets)
        self.datasets = [datasets[t] for t in self.tasks]
        if weights is None:
            p = np.full(len(self.tasks), 1.0 / len(self.tasks))
        else:
            if isinstance(weights, dict):
                unknown = set(weights) - set(self.tasks)
                if unknown:
                    raise ValueError(f"weights: unknown task(s) {sorted(unknown)}; tasks are {self.tasks}")
                w = np.array([float(weights.get(t, 0.0)) for t in self.tasks])
            else:
                w = np.asarray(weights, dtype=np.float64)
                if w.shape != (len(self.tasks),):
                    raise ValueError(f"weights: expected {len(self.tasks)} values, got {w.shape}")
            if np.any(w < 0) or w.sum() <= 0:
                raise ValueError(f"weights must be >= 0 with a positive sum, got {w.tolist()}")
            p = w / w.sum()
        self.probabilities = p
        self.seed = int(seed)
        self.epoch = 0
        self.with_task = with_task
        self.length = int(length) if length is not None else int(sum(len(d) for d in self.datasets))

    @classmethod
    def from_group(
        cls,
        data_dir: str | os.PathLike,
        group: str,
        split: str,
        *,
        n_demos: int | None = None,
        augment: Any = False,
        augment_per_task: dict[str, Any] | None = None,
        goal: str = "language",
        seed: int = 0,
        length: int | None = None,
        attr_train_weight: float | None = None,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
        subset_seed: int | None = None,
        with_task: bool = False,
    ) -> "MultiTaskDataset":
        """Build the group's datasets from ``<data_dir>/<task>-<split>`` folders.

        ``n_demos`` applies to every task. ``augment_per_task`` overrides ``augment`` for the
        named tasks. ``attr_train_weight`` (e.g. 0.5, the original's implicit value) gives the
        group's ``attr_train_task`` that probability in train mode; the default is uniform.
        """
        tasks = group_tasks(group, split)
        overrides = dict(augment_per_task or {})
        unknown = set(overrides) - set(tasks)
        if unknown:
            raise ValueError(f"augment_per_task: task(s) {sorted(unknown)} are not in group {group!r} ({split})")
        cache = EpisodeCache(cache_bytes)
        datasets = {}
        for task in tasks:
            folder = dataset_dir(data_dir, task, split)
            datasets[task] = DemoDataset(
                folder,
                n_demos=n_demos,
                subset_seed=subset_seed,
                goal=goal,
                augment=overrides.get(task, augment),
                seed=seed,
                cache=cache,
            )
        weights = None
        attr = attr_train_task(group)
        if attr_train_weight is not None and split == "train" and attr is not None and len(tasks) > 1:
            if not 0.0 <= attr_train_weight <= 1.0:
                raise ValueError(f"attr_train_weight must be in [0, 1], got {attr_train_weight}")
            rest = (1.0 - attr_train_weight) / (len(tasks) - 1)
            weights = {t: (attr_train_weight if t == attr else rest) for t in tasks}
        return cls(datasets, weights=weights, seed=seed, length=length, with_task=with_task)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        for d in self.datasets:
            d.set_epoch(epoch)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, idx: int) -> dict[str, Any]:
        if not 0 <= idx < self.length:
            raise IndexError(f"index {idx} out of range for a dataset of length {self.length}")
        return self.item(self.epoch, idx)

    def item(self, epoch: int, idx: int) -> dict[str, Any]:
        """Sample ``idx`` of pass ``epoch`` without changing the dataset's epoch (see
        :meth:`DemoDataset.item`)."""
        return self.sample(sample_rng(self.seed, epoch, idx))

    def draw(self, rng: np.random.Generator) -> tuple[int, int, int]:
        """(task index, episode index, action step): a task drawn from ``probabilities``, then
        a uniform episode of *that* task and a uniform action step of it."""
        k = int(rng.choice(len(self.tasks), p=self.probabilities))
        e, t = self.datasets[k].draw(rng)
        return k, e, t

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        """The sample of :meth:`draw`, augmented with the same ``rng``."""
        k, e, t = self.draw(rng)
        s = self.datasets[k].sample(rng, e, t)
        if self.with_task:
            s["task"] = self.tasks[k]
        return s
