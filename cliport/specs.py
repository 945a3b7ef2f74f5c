"""Spec files: YAML/JSON reading, ``extends``, the merge rule and dotted overrides.

A spec is plain data. ``extends: NAME_OR_PATH`` makes a spec a diff on another one, with one
merge rule applied node by node:

* a node whose ``type`` is unchanged merges key by key (recursively);
* a node whose ``type`` changes replaces the base node entirely;
* ``null`` removes a node: the option becomes null (no component; random weights; ...).

Dotted overrides (``place.crop_size=48``) are the same merge applied to a one-key diff, so
``streams.semantic.vision.type=imagenet_rn50`` replaces the vision node rather than leaving the
CLIP options behind. Values are parsed as YAML (``48``, ``true``, ``null``, ``[1, 2]``, ``{type: add}``).
"""
from __future__ import annotations

import contextlib
import copy
import json
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

from cliport.io import load_yaml, loads_json_strict
from cliport.registry import SpecError, suggest as _suggest

PRESET_PACKAGE = "cliport.presets"


def list_presets() -> list[str]:
    """Names of the presets shipped with the package."""
    folder = resources.files(PRESET_PACKAGE)
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def _yaml_problem(err: yaml.YAMLError) -> str:
    """`` at line L, column C: problem (context at line ..)`` on one line, lines and columns
    counted from 1, instead of PyYAML's multi-line text naming "<unicode string>"."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None)
    if mark is None or problem is None:
        return f": {' '.join(str(err).split())}"
    out = f" at line {mark.line + 1}, column {mark.column + 1}: {problem}"
    context, cmark = getattr(err, "context", None), getattr(err, "context_mark", None)
    if context:
        out += f" ({context}" + (f" at line {cmark.line + 1}, column {cmark.column + 1})" if cmark else ")")
    return out


def _read_file(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as err:
        raise SpecError(str(path), f"cannot read spec file: {err.strerror or err}") from None
    try:
        data = loads_json_strict(text) if path.suffix == ".json" else load_yaml(text)
    except json.JSONDecodeError as err:
        raise SpecError(str(path), f"not valid JSON at line {err.lineno}, column {err.colno}: {err.msg}") from None
    except ValueError as err:  # a duplicated JSON key
        raise SpecError(str(path), f"not valid JSON: {err}") from None
    except yaml.YAMLError as err:
        raise SpecError(str(path), f"not valid YAML{_yaml_problem(err)}") from None
    if not isinstance(data, dict):
        raise SpecError(str(path), "a spec file must contain a mapping at its top level")
    return data


def _locate(source: str, relative_to: Path | None) -> tuple[dict, Path | None, str]:
    """Find a spec by preset name or path; returns (data, its folder, a label for errors)."""
    candidate = Path(source)
    if relative_to is not None and not candidate.is_absolute():
        local = relative_to / candidate
        if local.is_file():
            return _read_file(local), local.parent, str(local)
    if candidate.suffix in (".yaml", ".yml", ".json") or candidate.is_file():
        if not candidate.is_file():
            looked = [(relative_to / candidate).resolve()] if relative_to is not None and not candidate.is_absolute() else []
            looked.append(candidate.resolve())
            raise SpecError(source, "spec file not found (looked for "
                            + " and ".join(str(p) for p in dict.fromkeys(looked)) + ")")
        return _read_file(candidate), candidate.parent, str(candidate)
    presets = list_presets()
    if source not in presets:
        raise SpecError(source, f"unknown preset{_suggest(source, presets)}")
    text = resources.files(PRESET_PACKAGE).joinpath(f"{source}.yaml").read_text()
    data = load_yaml(text)
    if not isinstance(data, dict):
        raise SpecError(f"preset {source}", "a spec file must contain a mapping at its top level")
    return data, None, f"preset {source}"


def merge(base: Any, diff: Any) -> Any:
    """Apply ``diff`` to ``base`` with the merge rule (returns a new object)."""
    if diff is None:
        return None
    if not isinstance(diff, Mapping) or not isinstance(base, Mapping):
        return copy.deepcopy(diff)
    if "type" in diff and "type" in base and diff["type"] != base["type"]:
        return copy.deepcopy(dict(diff))
    out = copy.deepcopy(dict(base))
    for key, value in diff.items():
        if key in out and isinstance(value, Mapping) and isinstance(out[key], Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _resolve_extends(data: dict, folder: Path | None, label: str, seen: tuple[str, ...]) -> dict:
    parent = data.get("extends")
    if parent is None:
        return {k: v for k, v in data.items() if k != "extends"}
    if not isinstance(parent, str):
        raise SpecError(f"{label}: extends", f"expected a preset name or a file path, got {parent!r}")
    try:
        base_data, base_folder, base_label = _locate(parent, folder)
    except SpecError as err:
        raise SpecError(f"{label}: extends", f"{parent!r}: {err.message}" if err.path == parent else str(err)) from None
    if base_label in seen:
        raise SpecError(f"{label}: extends", f"circular extends: {' -> '.join(seen + (base_label,))}")
    base = _resolve_extends(base_data, base_folder, base_label, seen + (base_label,))
    diff = {k: v for k, v in data.items() if k != "extends"}
    return merge(base, diff)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"place.crop_size=48"`` -> (["place", "crop_size"], 48)."""
    if "=" not in text:
        raise SpecError(text, "an override must look like dotted.path=value")
    key, raw = text.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise SpecError(key, "empty component in the dotted path")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as err:
        raise SpecError(key, f"cannot parse the value {raw!r}{_yaml_problem(err)}") from None
    return parts, value


def apply_overrides(spec: dict, overrides: Iterable[str] | Mapping[str, Any] | None) -> dict:
    """Apply dotted overrides (strings ``a.b=v`` or a mapping ``{"a.b": v}``) with the merge rule."""
    if not overrides:
        return spec
    items = (
        [(k.split("."), v) for k, v in overrides.items()]
        if isinstance(overrides, Mapping)
        else [parse_override(o) for o in overrides]
    )
    for parts, value in items:
        node: Any = spec
        for i, part in enumerate(parts[:-1]):
            if isinstance(node, Mapping) and isinstance(node.get(part), Mapping):
                node = node[part]
                continue
            if isinstance(node, Mapping) and node.get(part) is None:
                break  # the diff below creates the missing node
            raise SpecError(".".join(parts[: i + 1]), f"cannot set {'.'.join(parts)}: this is not a spec node")
        diff: Any = value
        for part in reversed(parts):
            diff = {part: diff}
        spec = merge(spec, diff)
    return spec


def source_chain(source: str | Path | Mapping) -> str | None:
    """Where a spec comes from, for error messages: ``a.yaml (extends b.yaml -> preset cliport)``;
    None for a mapping or a preset that extends nothing. Never raises."""
    if isinstance(source, Mapping):
        return None
    labels = []
    try:
        data, folder, label = _locate(str(source), None)
        labels.append(label)
        while isinstance(data, dict) and isinstance(data.get("extends"), str) and len(labels) < 20:
            data, folder, label = _locate(data["extends"], folder)
            labels.append(label)
    except (SpecError, OSError):
        pass
    if not labels or labels[0].startswith("preset "):  # a preset's own errors name the option alone
        return None
    return labels[0] + (f" (extends {' -> '.join(labels[1:])})" if len(labels) > 1 else "")


@contextlib.contextmanager
def naming_source(source: str | Path | Mapping):
    """Re-raise a :class:`SpecError` from inside the block with the spec file (and its
    ``extends`` chain) it came from."""
    try:
        yield
    except SpecError as err:
        chain = source_chain(source)
        if chain is None or chain.split(" ")[0] in str(err):
            raise
        raise SpecError(err.path, f"{err.message} [in {chain}]") from None


def load_spec(source: str | Path | Mapping, overrides: Iterable[str] | Mapping[str, Any] | None = None) -> dict:
    """Read a spec (preset name, YAML/JSON path or mapping), resolve ``extends`` and apply overrides.

    The result is plain data, not yet validated; ``validate`` checks it and fills in defaults.
    """
    if isinstance(source, Mapping):
        data, folder, label = copy.deepcopy(dict(source)), None, "<spec>"
    else:
        data, folder, label = _locate(str(source), None)
    spec = _resolve_extends(data, folder, label, (label,))
    return apply_overrides(spec, overrides)


def dump_spec(spec: Mapping) -> str:
    """YAML text of a spec, keys in their natural order."""
    return yaml.safe_dump(dict(spec), sort_keys=False, default_flow_style=False)


def without_pretrained(spec: Mapping) -> dict:
    """A copy of ``spec`` with every ``weights`` option set to null (random initialisation).

    Used for work that needs the architecture but not the pretrained values (parameter counts,
    tests, CPU smoke runs); the result is still a valid spec.
    """

    def strip(node):
        if isinstance(node, Mapping):
            return {k: (None if k == "weights" else strip(v)) for k, v in node.items()}
        if isinstance(node, list):
            return [strip(v) for v in node]
        return node

    return strip(copy.deepcopy(dict(spec)))
