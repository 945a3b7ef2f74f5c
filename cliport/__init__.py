"""cliport: language-conditioned pick-and-place policies (CLIPort, CoRL 2021).

Public API::

    spec = cliport.load_spec("cliport", ["place.crop_size=48"])   # preset or file + overrides
    resolved = cliport.validate(spec)                              # SpecError names the path
    policy = cliport.create_policy(spec)
    cliport.save(policy, "run/model"); policy = cliport.load("run/model")
"""
from __future__ import annotations

import importlib
from typing import Any, Mapping

from cliport.io import load, save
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
    Registry,
    SpecError,
    registries,
)
from cliport.specs import apply_overrides, dump_spec, list_presets, load_spec

__version__ = "0.1.0"

__all__ = [
    "load_spec", "validate", "create_policy", "save", "load", "list_presets", "list_components",
    "apply_overrides", "dump_spec", "SpecError", "Registry", "Child", "DERIVED", "registries",
    "VISION_ENCODERS", "TEXT_ENCODERS", "STREAMS", "FCNS", "FUSIONS", "HEADS", "POLICIES",
    "save_pretrained", "from_pretrained", "push_to_hub",
]

_COMPONENT_MODULES = ("cliport.encoders", "cliport.fusion", "cliport.streams", "cliport.heads", "cliport.policy")


def _register_builtins() -> None:
    """Import the modules that register the built-in components (once)."""
    for name in _COMPONENT_MODULES:
        importlib.import_module(name)


def validate(spec: Mapping[str, Any] | str) -> dict:
    """Validate a whole policy spec before any weight is allocated; returns it with defaults filled."""
    _register_builtins()
    if not isinstance(spec, Mapping):
        spec = load_spec(spec)
    return POLICIES.validate(dict(spec), "")


def create_policy(spec: Mapping[str, Any] | str, overrides=None):
    """Build a policy from a preset name, a spec file or a spec mapping (validated first)."""
    if not isinstance(spec, Mapping):
        spec = load_spec(spec, overrides)
    elif overrides:
        spec = apply_overrides(dict(spec), overrides)
    resolved = validate(spec)
    return POLICIES.build(resolved)


def list_components() -> dict[str, list[str]]:
    """Registered component names per role."""
    _register_builtins()
    return {role: reg.names() for role, reg in registries().items()}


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
