"""cliport: language-conditioned pick-and-place policies (CLIPort, CoRL 2021).

Public API::

    spec = cliport.load_spec("cliport", ["place.crop_size=48"])   # preset or file + overrides
    resolved = cliport.validate(spec)                              # SpecError names the path
    policy = cliport.create_policy(spec)
    cliport.save(policy, "run/model"); policy = cliport.load("run/model")
"""
from __future__ import annotations

from cliport._version import __version__
from cliport.build import create_policy, list_components, validate
from cliport.errors import CliportError
from cliport.registry import (
    DERIVED,
    FCNS,
    FUSIONS,
    HEADS,
    POLICIES,
    STREAMS,
    TEXT_ENCODERS,
    VISION_ENCODERS,
    Child,
    MultipleOf,
    Range,
    Registry,
    SpecError,
    join_path,
    registries,
)
from cliport.saving import load, save
from cliport.specs import apply_overrides, dump_spec, list_presets, load_spec

__all__ = [
    "load_spec", "validate", "create_policy", "save", "load", "list_presets", "list_components",
    "apply_overrides", "dump_spec", "CliportError", "SpecError", "Registry", "Child", "DERIVED", "Range", "MultipleOf",
    "join_path", "registries",
    "VISION_ENCODERS", "TEXT_ENCODERS", "STREAMS", "FCNS", "FUSIONS", "HEADS", "POLICIES",
    "save_pretrained", "from_pretrained", "push_to_hub", "__version__",
]


def save_pretrained(policy, directory, **card):
    """Hugging Face style save with a model card (:func:`cliport.hub.save_pretrained`)."""
    from cliport.hub import save_pretrained as run

    return run(policy, directory, **card)


def from_pretrained(name_or_path, **kwargs):
    """Load from a folder or a Hub repo id (:func:`cliport.hub.from_pretrained`)."""
    from cliport.hub import from_pretrained as run

    return run(name_or_path, **kwargs)


def push_to_hub(policy, repo_id, **kwargs):
    """Save with a model card and upload to the Hub (:func:`cliport.hub.push_to_hub`)."""
    from cliport.hub import push_to_hub as run

    return run(policy, repo_id, **kwargs)
