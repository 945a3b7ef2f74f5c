"""Building policies from specs: validation of the whole tree, then construction.

Importing the built-in component modules registers them; ``validate`` and ``create_policy``
do that first, so the registries are complete whatever was imported before.
"""
from __future__ import annotations

import importlib
from typing import Any, Mapping

from cliport.registry import POLICIES, registries
from cliport.specs import apply_overrides, load_spec, naming_source

_COMPONENT_MODULES = ("cliport.encoders", "cliport.fusion", "cliport.streams", "cliport.heads", "cliport.policy")


def _register_builtins() -> None:
    """Import the modules that register the built-in components (once)."""
    for name in _COMPONENT_MODULES:
        importlib.import_module(name)


def validate(spec: Mapping[str, Any] | str) -> dict:
    """Validate a whole policy spec before any weight is allocated; returns it with defaults filled."""
    _register_builtins()
    if not isinstance(spec, Mapping):
        with naming_source(spec):
            return POLICIES.validate(dict(load_spec(spec)), "")
    return POLICIES.validate(dict(spec), "")


def create_policy(spec: Mapping[str, Any] | str, overrides=None):
    """Build a policy from a preset name, a spec file or a spec mapping (validated first)."""
    _register_builtins()
    if not isinstance(spec, Mapping):
        with naming_source(spec):  # errors name the spec file and its extends chain
            return POLICIES.build(dict(load_spec(spec, overrides)))
    if overrides:
        spec = apply_overrides(dict(spec), overrides)
    return POLICIES.build(dict(spec))  # build validates the whole tree once, before any weight exists


def list_components() -> dict[str, list[str]]:
    """Registered component names per role."""
    _register_builtins()
    return {role: reg.names() for role, reg in registries().items()}
