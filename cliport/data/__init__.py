"""Demonstrations and datasets: episode files, oracle demo generation, training datasets with
SE(2) augmentation, multi-task sampling and an episode cache."""
from cliport.data.augment import AugmentConfig, sample_transform, transform_pixel, warp
from cliport.data.cache import EpisodeCache
from cliport.data.dataset import DemoDataset, collate_batch, make_loader, sample_from_episode
from cliport.data.demos import GenerationError, GenerationReport, dataset_dir, generate, run_episode, split_seed
from cliport.data.episode import Episode, EpisodeError, Step, read_episode, read_episode_meta, write_episode
from cliport.data.manifest import dataset_info, load_manifest, verify_dataset
from cliport.data.multitask import GROUPS, MultiTaskDataset, attr_train_task, group_tasks, is_group
from cliport.data.sampler import TrainSampler, read_episode_by_seed, seeds, split_dir

__all__ = [
    "AugmentConfig", "sample_transform", "transform_pixel", "warp",
    "EpisodeCache",
    "DemoDataset", "collate_batch", "make_loader", "sample_from_episode",
    "GenerationError", "GenerationReport", "dataset_dir", "generate", "run_episode", "split_seed",
    "Episode", "EpisodeError", "Step", "read_episode", "read_episode_meta", "write_episode",
    "dataset_info", "load_manifest", "verify_dataset",
    "GROUPS", "MultiTaskDataset", "attr_train_task", "group_tasks", "is_group",
    "TrainSampler", "read_episode_by_seed", "seeds", "split_dir",
]
