"""Bring in what people already have: the original code's released checkpoints and datasets.

Both are pickles; they are read with :mod:`cliport.convert.unpickle`, which never runs
pickled code (checkpoints through torch's weights-only ``torch.load``, datasets through a
data-only unpickler).
"""
from cliport.convert.unpickle import (
    Checkpoint,
    DamagedFileError,
    Placeholder,
    UnsafePickleError,
    read_torch_checkpoint,
    restricted_load,
    restricted_loads,
)

__all__ = [
    "Checkpoint", "DamagedFileError", "Placeholder", "UnsafePickleError",
    "read_torch_checkpoint", "restricted_load", "restricted_loads", "convert_checkpoint",
    "convert_original_dataset",
]


def convert_checkpoint(*args, **kwargs):
    """See :func:`cliport.convert.checkpoint.convert_checkpoint`."""
    from cliport.convert.checkpoint import convert_checkpoint as run

    return run(*args, **kwargs)


def convert_original_dataset(*args, **kwargs):
    """See :func:`cliport.convert.dataset.convert_original_dataset`."""
    from cliport.convert.dataset import convert_original_dataset as run

    return run(*args, **kwargs)
