"""Every error class the library defines derives from CliportError and keeps its built-in base."""
import importlib
import inspect
import pickle
import pkgutil

import pytest

import cliport
from cliport.errors import CliportError

# Modules that need optional packages or a simulator to import are skipped, not failed: the
# walk covers every module this environment can import (the test extra has them all).
OPTIONAL = ("ray", "pybullet", "gymnasium", "open_clip", "timm", "transformers", "huggingface_hub", "moviepy")


def _package_modules():
    for info in pkgutil.walk_packages(cliport.__path__, "cliport."):
        if info.name.endswith("__main__"):
            continue
        try:
            yield importlib.import_module(info.name)
        except ImportError as err:
            if getattr(err, "name", None) and err.name.split(".")[0] in OPTIONAL:
                continue
            raise


def _exception_classes():
    found = {}
    for module in _package_modules():
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if issubclass(obj, BaseException) and obj.__module__.startswith("cliport"):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return found


def test_every_library_exception_is_a_cliport_error():
    classes = _exception_classes()
    # the walk found the known ones (so an empty or broken walk cannot pass)
    for name in ("cliport.schema.SpecError", "cliport.ablate.TableError", "cliport.checkpoint.CheckpointError",
                 "cliport.convert.unpickle.UnsafePickleError", "cliport.data.episode.EpisodeError",
                 "cliport.backends.WorkerLost", "cliport.encoders.shared.WeightsNotFoundError"):
        assert name in classes
    outside = sorted(name for name, cls in classes.items() if not issubclass(cls, CliportError))
    assert outside == []


@pytest.mark.parametrize("name, base", [
    ("cliport.registry.SpecError", ValueError),
    ("cliport.ablate.TableError", ValueError),
    ("cliport.convert.unpickle.UnsafePickleError", pickle.UnpicklingError),
    ("cliport.convert.unpickle.DamagedFileError", ValueError),
    ("cliport.convert.checkpoint.ConversionError", ValueError),
    ("cliport.envs.task.SceneError", RuntimeError),
    ("cliport.envs.objects.ObjectsFolderMissing", FileNotFoundError),
    ("cliport.checkpoint.CheckpointError", RuntimeError),
    ("cliport.data.demos.GenerationError", RuntimeError),
    ("cliport.data.episode.EpisodeError", ValueError),
    ("cliport.encoders.shared.WeightsNotFoundError", FileNotFoundError),
    ("cliport.backends.BackendUnavailable", RuntimeError),
    ("cliport.backends.WorkerLost", RuntimeError),
])
def test_errors_keep_their_builtin_base(name, base):
    module, cls_name = name.rsplit(".", 1)
    cls = getattr(importlib.import_module(module), cls_name)
    assert issubclass(cls, CliportError) and issubclass(cls, base)


def test_one_except_clause_catches_a_spec_error():
    with pytest.raises(CliportError, match=r"^place\.crop_size: must be a multiple of 16"):
        cliport.validate(cliport.load_spec("transporter", ["place.crop_size=40"]))
    assert cliport.CliportError is CliportError
