"""Saving and loading policies: a folder with the weights (safetensors) and the resolved spec (JSON).

``cliport.save`` / ``cliport.load`` are these functions. The spec file records the weights'
size and SHA-256, checked before the weights are read.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from cliport._version import __version__
from cliport.build import create_policy
from cliport.io import atomic_save_tensors, atomic_write_json, file_record_mismatch, read_json
from cliport.specs import apply_overrides

if TYPE_CHECKING:  # torch is imported where it is used, so `import cliport` stays light
    import torch

WEIGHTS_FILE = "weights.safetensors"
SPEC_FILE = "spec.json"
FORMAT = "cliport-policy/1"


def save(policy: "torch.nn.Module", directory: str | os.PathLike) -> Path:
    """Write the policy's weights (trainable parts and buffers; frozen shared encoders are not
    part of its state) as safetensors, and its resolved spec as JSON, into ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    spec = getattr(policy, "spec", None)
    if spec is None:
        raise ValueError("this policy has no resolved spec; build it with cliport.create_policy")
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    record = {"file": WEIGHTS_FILE, **atomic_save_tensors(directory / WEIGHTS_FILE, state, {"format": FORMAT})}
    del state
    # The spec file is written last and carries the weights' size and SHA-256, which load() checks.
    atomic_write_json(directory / SPEC_FILE, {"format": FORMAT, "cliport_version": __version__, "spec": spec,
                                              "weights": record})
    return directory


def _expected_weights(directory: Path, meta: dict) -> tuple[dict, Path] | None:
    """The size and SHA-256 the weights file must have, and the file that says so: the record
    in spec.json, else a training checkpoint's manifest.json; None for folders with neither
    (written before checksums were recorded)."""
    record = meta.get("weights")
    if isinstance(record, dict) and "sha256" in record:
        return record, directory / SPEC_FILE
    manifest = directory / "manifest.json"
    if manifest.is_file():
        files = read_json(manifest).get("files")
        if isinstance(files, dict) and isinstance(files.get(WEIGHTS_FILE), dict):
            return files[WEIGHTS_FILE], manifest
    return None


def check_weights_file(directory: str | os.PathLike, meta: dict) -> None:
    """Raise ``ValueError`` naming the file when the weights differ from their recorded size
    or SHA-256 (a truncated copy, a flipped bit)."""
    directory = Path(directory)
    path = directory / WEIGHTS_FILE
    expected = _expected_weights(directory, meta)
    if expected is None:
        return
    record, source = expected
    problem = file_record_mismatch(path, record, source.name)
    if problem == "missing":
        raise FileNotFoundError(f"{path}: weights file not found")
    if problem is not None:
        raise ValueError(f"{path}: damaged weights file ({problem})")


def load_state(path: str | os.PathLike, device: "str | torch.device" = "cpu") -> "dict[str, torch.Tensor]":
    """Read a safetensors file with an error naming the file when it is missing or damaged."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weights file not found")
    try:
        return load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable safetensors file ({err})") from None


def _looks_like_repo_id(name: str) -> bool:
    """``owner/name`` with the Hub's characters, and nothing that reads as a local path."""
    import re

    return re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*", name) is not None \
        and not name.endswith((".json", ".safetensors", ".ckpt")) and not Path(name.split("/")[0]).is_dir()


def resolve_policy_folder(path: str | os.PathLike) -> Path:
    """The folder holding ``spec.json`` that ``path`` names: a saved policy or checkpoint folder
    itself, a run folder (``cliport train`` or ``convert``: its newest checkpoint), or a run's
    ``checkpoints/last`` file (the checkpoint it names)."""
    from cliport import checkpoint as ckpt

    path = Path(path)
    if path.is_file() and path.name == "last" and path.parent.name == "checkpoints":
        return ckpt.resolve(path.parent.parent, "last")[0][1]
    if path.is_dir() and (path / SPEC_FILE).is_file():
        return path
    if path.is_dir() and (path / "checkpoints").is_dir():
        return ckpt.resolve(path, "last")[0][1]
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such folder (expected a saved policy, a checkpoint or a run folder)")
    raise FileNotFoundError(f"{path}: neither a saved policy or checkpoint ({SPEC_FILE}), a run folder "
                            f"(checkpoints/) nor a run's checkpoints/last file")


def load(directory: str | os.PathLike, device: "str | torch.device" = "cpu", overrides=None) -> "torch.nn.Module":
    """Rebuild a policy from the spec saved beside its weights and load the weights.

    ``directory`` may be a saved policy or checkpoint folder, a run folder (its newest
    checkpoint) or a run's ``checkpoints/last`` file; a name that is no local path but looks like
    a Hub repo id (``owner/name``) goes to :func:`cliport.hub.from_pretrained`.

    ``overrides`` (dotted ``key=value`` strings) may change how pretrained encoders are found
    (for example a local weights path), never the trained architecture. The weights file is
    checked against the size and SHA-256 recorded when it was saved before it is read.
    """
    if not Path(directory).exists() and _looks_like_repo_id(str(directory)):
        from cliport.hub import from_pretrained

        return from_pretrained(str(directory), device=str(device), overrides=overrides)
    directory = resolve_policy_folder(directory)
    meta = read_json(directory / SPEC_FILE)
    if not isinstance(meta, dict) or "spec" not in meta:
        raise ValueError(f"{directory / SPEC_FILE}: missing the 'spec' field")
    check_weights_file(directory, meta)
    policy = create_policy(apply_overrides(meta["spec"], overrides))
    state = load_state(directory / WEIGHTS_FILE, device="cpu")
    result = policy.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"{directory / WEIGHTS_FILE}: weights do not match the saved spec "
            f"(missing {result.missing_keys[:5]}, unexpected {result.unexpected_keys[:5]})"
        )
    return policy.to(device)
