"""Demonstrations and datasets: episode files, oracle demo generation, training datasets with
SE(2) augmentation, multi-task sampling and an episode cache.

Names are imported on first use, so demo-generation workers never pay for importing torch.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "augment": ["AugmentConfig", "sample_transform", "transform_pixel", "warp"],
    "cache": ["EpisodeCache"],
    "dataset": ["DemoDataset", "collate_batch", "make_loader", "sample_from_episode", "sample_rng"],
    "demos": ["GenerationError", "GenerationReport", "dataset_dir", "generate", "run_episode", "split_seed"],
    "episode": ["Episode", "EpisodeError", "Step", "read_episode", "read_episode_meta", "write_episode"],
    "manifest": ["dataset_info", "load_manifest", "verify_dataset"],
    "multitask": ["GROUPS", "MultiTaskDataset", "attr_train_task", "group_tasks", "is_group"],
    "sampler": ["TrainSampler", "read_episode_by_seed", "seeds"],
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'cliport.data' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"cliport.data.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
