"""What the trainer and evaluator use: a stateless batch sampler and stored-seed look-ups."""
from __future__ import annotations

import os
from typing import Any, Sequence


from cliport.data.dataset import DEFAULT_CACHE_BYTES, DemoDataset, collate_batch
from cliport.data.demos import dataset_dir, episode_filename
from cliport.data.episode import Episode, EpisodeError, read_episode
from cliport.data.manifest import load_manifest
from cliport.data.multitask import MultiTaskDataset, is_group

__all__ = ["TrainSampler", "seeds", "read_episode_by_seed"]


def seeds(root: str | os.PathLike, task: str, split: str) -> list[int]:
    """The stored episode seeds of a dataset folder, in order (from its manifest).

    Raises ``FileNotFoundError`` if the folder or its manifest does not exist, and
    :class:`EpisodeError` (a ``ValueError``) if the manifest is malformed.
    """
    folder = dataset_dir(root, task, split)
    if not (folder / "manifest.json").is_file():
        raise FileNotFoundError(f"{folder}: no dataset here (generate it with `cliport demos`)")
    return [int(s) for s in load_manifest(folder)["seeds"]]


def read_episode_by_seed(root: str | os.PathLike, task: str, split: str, seed: int) -> Episode:
    """The stored episode of scene ``seed``."""
    folder = dataset_dir(root, task, split)
    if int(seed) not in seeds(root, task, split):
        raise EpisodeError(folder / "manifest.json", f"no episode with seed {seed} in this dataset")
    return read_episode(folder / "episodes" / episode_filename(int(seed)), cameras=False)


class TrainSampler:
    """Stateless training batches over a :class:`DemoDataset` (or a multi-task group's datasets):
    sample ``j`` of training step ``s`` is the dataset's own drawn sample ``j`` of pass ``s``
    (``dataset.item(s, j)``, the same as ``dataset.set_epoch(s); dataset[j]``), seeded by
    :func:`~cliport.data.dataset.sample_rng` alone, so a batch depends only on the seed, the step
    and the indices (not on workers, ranks or what was drawn before).

    ``task`` is a task name (folder ``<root>/<task>-<split>``) or a multi-task group
    (``multi-...``, see :mod:`cliport.data.multitask`). ``augment`` is the SE(2) setting for all
    tasks (default on, as in training); ``augment_per_task`` overrides it per task.
    """

    def __init__(
        self,
        task: str,
        *,
        n_demos: int | None,
        root: str | os.PathLike,
        seed: int = 0,
        split: str = "train",
        goal: str = "language",
        augment: Any = True,
        augment_per_task: dict[str, Any] | None = None,
        subset_seed: int | None = None,
        attr_train_weight: float | None = None,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
    ):
        self.task = task
        self.seed = seed
        if is_group(task):
            self.dataset: DemoDataset | MultiTaskDataset = MultiTaskDataset.from_group(
                root, task, split, n_demos=n_demos, augment=augment, augment_per_task=augment_per_task,
                goal=goal, seed=seed, attr_train_weight=attr_train_weight, cache_bytes=cache_bytes,
                subset_seed=subset_seed)
        else:
            if augment_per_task:
                unknown = set(augment_per_task) - {task}
                if unknown:
                    raise ValueError(f"augment_per_task: task(s) {sorted(unknown)} are not {task!r}")
                augment = augment_per_task.get(task, augment)
            self.dataset = DemoDataset(dataset_dir(root, task, split), n_demos=n_demos, subset_seed=subset_seed,
                                       goal=goal, augment=augment, seed=seed, cache_bytes=cache_bytes)

    def check_episodes(self) -> None:
        """Read every episode training will draw from, in full; raise naming each damaged file."""
        for dataset in getattr(self.dataset, "datasets", [self.dataset]):
            dataset.check_episodes()

    def step_batch(self, step: int, indices: Sequence[int]) -> dict[str, Any]:
        """Samples ``indices`` of training step ``step``, collated (``image`` [B, 6, 320, 160], ...)."""
        return collate_batch([self.dataset.item(step, j) for j in indices])
