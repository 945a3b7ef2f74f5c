"""Training datasets over demonstration folders, yielding the batches of docs/architecture.md.

A sample is drawn as in the paper: a uniform episode, then a uniform step that has an action
(the terminal observation has none). Every random draw of sample ``idx`` comes from
``numpy.random.default_rng([seed, epoch, idx])``, so a sample depends only on the dataset's
seed, its epoch and the index: the same with any number of DataLoader workers, in any order.
``set_epoch(e)`` gives fresh draws for the next pass.

Sample fields: ``image`` [6, 320, 160] float32 (color 0-255, height in metres x3), ``goal``
(the instruction string, or a goal image [6, 320, 160] for ``goal="image"``: the next step for
``-seq`` tasks, the final step otherwise; absent for ``goal="none"``), ``pick`` [2] long,
``pick_theta`` float32 (0: the oracle's pick is always the identity), ``place`` [2] long and
``place_theta`` float32 (the place angle relative to the pick, as in the original).
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from cliport.data.augment import AugmentConfig, sample_transform, warp_array
from cliport.data.cache import EpisodeCache
from cliport.data.episode import Episode, EpisodeError, read_episode
from cliport.data.manifest import load_manifest
from cliport.geometry import IMAGE_SHAPE

__all__ = ["DemoDataset", "collate_batch", "make_loader", "sample_from_episode", "sample_rng", "DEFAULT_CACHE_BYTES",
           "TASK_COMPLETED"]

DEFAULT_CACHE_BYTES = 2 << 30
TASK_COMPLETED = "task completed."
GOALS = ("language", "image", "none")


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The generator of every draw of sample ``index`` in pass ``epoch``: the one seeding rule of
    the datasets and of the trainer (whose pass is its step, and whose index is the sample's
    position in the step's global batch)."""
    return np.random.default_rng([int(seed), int(epoch), int(index)])


def _clamp_pixel(p) -> tuple[int, int]:
    return (min(max(int(p[0]), 0), IMAGE_SHAPE[0] - 1), min(max(int(p[1]), 0), IMAGE_SHAPE[1] - 1))


def sample_from_episode(
    ep: Episode,
    t: int,
    *,
    goal: str = "language",
    seq: bool = False,
    augment: AugmentConfig = AugmentConfig(enabled=False),
    rng: np.random.Generator | None = None,
) -> dict[str, Any]:
    """The training sample of action step ``t`` of ``ep`` (see the module docstring)."""
    if not 0 <= t < ep.n_actions:
        raise IndexError(f"{ep.path}: step {t} has no action (episode has {ep.n_actions} actions)")
    image = ep.image(t)  # numpy: single-threaded next to a training process
    pick, place = ep.pick_pix[t], ep.place_pix[t]
    pick_theta = 0.0
    place_theta = float(ep.place_theta[t]) - float(ep.pick_theta[t])
    goal_image = None
    if goal == "image":
        goal_image = ep.image(t + 1 if seq else ep.n_steps - 1)
    if augment.enabled:
        if rng is None:
            raise ValueError("augmentation needs a numpy Generator (rng)")
        tf = sample_transform(rng, [pick, place], augment)
        pick, place = tf.pixels
        if not tf.identity:
            if goal_image is not None:
                both = warp_array(np.stack([image, goal_image]), tf.matrix, augment.interpolation)
                image, goal_image = both[0], both[1]
            else:
                image = warp_array(image, tf.matrix, augment.interpolation)
    sample: dict[str, Any] = {
        "image": torch.from_numpy(image),
        "pick": torch.tensor(_clamp_pixel(pick), dtype=torch.long),
        "pick_theta": torch.tensor(pick_theta, dtype=torch.float32),
        "place": torch.tensor(_clamp_pixel(place), dtype=torch.long),
        "place_theta": torch.tensor(place_theta, dtype=torch.float32),
    }
    if goal == "language":
        text = ep.instructions[t]
        if not text:
            warnings.warn(f"{ep.path}: step {t} has no instruction; using {TASK_COMPLETED!r}", stacklevel=2)
            text = TASK_COMPLETED
        sample["goal"] = text
    elif goal == "image":
        sample["goal"] = torch.from_numpy(goal_image)
    return sample


def collate_batch(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack samples into a batch: tensors stacked, instruction strings as a list."""
    if not samples:
        raise ValueError("cannot collate an empty batch")
    out: dict[str, Any] = {}
    for key in samples[0]:
        vals = [s[key] for s in samples]
        # Tensors are stacked as they are (in a loader worker torch runs one thread; without
        # workers the stack runs between the trainer's own steps); anything else is a list.
        out[key] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else list(vals)
    return out


def _damaged(problems: list[str]) -> str:
    shown = problems[:10] + ([f"... and {len(problems) - 10} more"] if len(problems) > 10 else [])
    return (f"{len(problems)} of the episodes to be used are damaged: " + "; ".join(shown)
            + ". Regenerate them (`cliport demos`; `cliport data verify FOLDER` lists every problem)")


class DemoDataset(Dataset):
    """Samples of one task's demonstration folder (``<root>/<task>-<split>``).

    Args:
        folder: the dataset folder (it holds ``manifest.json``).
        n_demos: use exactly this many episodes (an error if the folder has fewer); ``None`` = all.
            By default the *first* n in seed order, so smaller sets are nested in larger ones;
            with ``subset_seed`` a seeded random subset instead (the original's choice).
        goal: ``"language"`` (instruction strings), ``"image"`` (goal images) or ``"none"``.
        augment: ``False``/``True``/dict/:class:`AugmentConfig` (SE(2), see ``augment.py``).
        seq: goal image = next step (``-seq`` tasks) instead of the final step; default from the
            task name.
        seed: seeds every draw (with the epoch and the sample index).
        length: nominal ``len()``; default the number of action steps in the chosen episodes.
        sequential: enumerate every (episode, step) once in order instead of drawing (for
            validation losses); ``len()`` is then the number of action steps.
        cache: an :class:`EpisodeCache` to share, or ``cache_bytes`` for a new one (0 = off).
    """

    def __init__(
        self,
        folder: str | os.PathLike,
        *,
        n_demos: int | None = None,
        subset_seed: int | None = None,
        goal: str = "language",
        augment: Any = False,
        seq: bool | None = None,
        seed: int = 0,
        length: int | None = None,
        sequential: bool = False,
        cache: EpisodeCache | None = None,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
        with_meta: bool = False,
    ):
        self.folder = Path(folder)
        if goal not in GOALS:
            raise ValueError(f"goal: expected one of {GOALS}, got {goal!r}")
        manifest = load_manifest(self.folder)
        self.task: str = manifest["task"]
        self.split: str = manifest["split"]
        episodes = list(manifest["episodes"])
        if n_demos is not None:
            if n_demos < 1:
                raise ValueError(f"n_demos must be >= 1, got {n_demos}")
            if n_demos > len(episodes):
                raise EpisodeError(self.folder / "manifest.json", f"asked for n_demos={n_demos} but the dataset holds {len(episodes)} episodes")
            if subset_seed is None:
                episodes = episodes[:n_demos]
            else:
                pick = np.random.default_rng(subset_seed).choice(len(episodes), size=n_demos, replace=False)
                episodes = [episodes[i] for i in sorted(pick)]
        for e in episodes:
            if int(e["n_steps"]) < 2:
                raise EpisodeError(self.folder / e["file"], "episode has no action step")
        self.episodes = episodes
        self.paths = [self.folder / e["file"] for e in episodes]
        self._check_sizes()
        self.seeds = [int(e["seed"]) for e in episodes]
        self.n_actions = np.array([int(e["n_steps"]) - 1 for e in episodes], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(self.n_actions)])
        self.goal = goal
        self.augment = AugmentConfig.coerce(augment)
        self.seq = ("-seq" in self.task) if seq is None else bool(seq)
        self.seed = int(seed)
        self.epoch = 0
        self.sequential = sequential
        self.length = int(self._offsets[-1]) if (length is None or sequential) else int(length)
        self.cache = cache if cache is not None else EpisodeCache(cache_bytes)
        self.with_meta = with_meta

    # -- episodes -----------------------------------------------------------------------------
    @property
    def n_episodes(self) -> int:
        return len(self.paths)

    def episode(self, i: int) -> Episode:
        path = self.paths[i]
        ep = self.cache.get(str(path), lambda: read_episode(path, cameras=False))
        expected = int(self.episodes[i]["n_steps"])
        if ep.n_steps != expected:
            raise EpisodeError(path, f"{ep.n_steps} steps, but the manifest says {expected}")
        return ep

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    # -- sampling -----------------------------------------------------------------------------
    def rng_for(self, idx: int) -> np.random.Generator:
        return sample_rng(self.seed, self.epoch, idx)

    def item(self, epoch: int, idx: int) -> dict[str, Any]:
        """Drawn sample ``idx`` of pass ``epoch`` (what ``set_epoch(epoch)`` then ``[idx]`` gives for
        a drawing dataset), without changing the dataset's epoch; any ``idx >= 0``."""
        return self.sample(sample_rng(self.seed, epoch, idx))

    def draw(self, rng: np.random.Generator) -> tuple[int, int]:
        """A uniform episode, then a uniform action step of it."""
        e = int(rng.integers(self.n_episodes))
        t = int(rng.integers(self.n_actions[e]))
        return e, t

    def sample(self, rng: np.random.Generator, e: int | None = None, t: int | None = None) -> dict[str, Any]:
        if e is None:
            e, t = self.draw(rng)
        ep = self.episode(e)
        s = sample_from_episode(ep, t, goal=self.goal, seq=self.seq, augment=self.augment, rng=rng)
        if self.with_meta:
            s.update(task=self.task, seed=self.seeds[e], step=t)
        return s

    def _check_sizes(self) -> None:
        """Every chosen episode file exists and has the size its manifest records (cheap)."""
        problems = []
        for path, e in zip(self.paths, self.episodes):
            try:
                size = path.stat().st_size
            except OSError as err:
                problems.append(f"{path}: {err.strerror or err}")
                continue
            if "bytes" in e and size != int(e["bytes"]):
                problems.append(f"{path}: {size} bytes, its manifest records {int(e['bytes'])} (truncated or replaced)")
        if problems:
            raise EpisodeError(self.folder / "manifest.json", _damaged(problems))

    def check_episodes(self) -> None:
        """Read every chosen episode in full (what ``cliport data verify`` does for them); raise
        one :class:`EpisodeError` naming every damaged file. Training calls it before step 0."""
        problems = []
        for path, e in zip(self.paths, self.episodes):
            try:
                ep = read_episode(path)
            except EpisodeError as err:
                problems.append(str(err))
                continue
            if ep.seed != int(e["seed"]) or ep.n_steps != int(e["n_steps"]):
                problems.append(f"{path}: seed {ep.seed} with {ep.n_steps} steps, its manifest records seed "
                                f"{e['seed']} with {e['n_steps']}")
        if problems:
            raise EpisodeError(self.folder / "manifest.json", _damaged(problems))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, idx: int) -> dict[str, Any]:
        if not 0 <= idx < self.length:
            raise IndexError(f"index {idx} out of range for a dataset of length {self.length}")
        rng = self.rng_for(idx)
        if self.sequential:
            e = int(np.searchsorted(self._offsets, idx, side="right") - 1)
            return self.sample(rng, e, int(idx - self._offsets[e]))
        return self.sample(rng)


def make_loader(
    dataset: Dataset,
    batch_size: int,
    *,
    num_workers: int = 0,
    shuffle: bool = False,
    drop_last: bool = False,
    pin_memory: bool = False,
    persistent_workers: bool = False,
    seed: int = 0,
    multiprocessing_context: str | None = None,
) -> DataLoader:
    """A DataLoader with :func:`collate_batch`. Samples are already random draws, so
    ``shuffle`` only matters for ``sequential`` datasets (seeded by ``seed``)."""
    gen = torch.Generator().manual_seed(seed) if shuffle else None
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        generator=gen,
        num_workers=num_workers,
        collate_fn=collate_batch,
        drop_last=drop_last,
        pin_memory=pin_memory,
        persistent_workers=persistent_workers and num_workers > 0,
        multiprocessing_context=multiprocessing_context if num_workers > 0 else None,
    )
