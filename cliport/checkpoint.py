"""Training checkpoints: one folder per saved step, written atomically.

Layout of ``RUN/checkpoints/``::

    step-0001000/
        weights.safetensors   trainable weights (written by ``cliport.save``)
        spec.json             the resolved spec (written by ``cliport.save``)
        optimizer.safetensors optimizer tensors (Adam moments, step counters)
        optimizer.json        the rest of the optimizer state (hyper-parameters, layout)
        state.json            step, RNG states, training arguments
        manifest.json         size and SHA-256 of every other file; written last
    last                      text file naming the newest complete folder

A checkpoint folder is first written as ``.tmp-step-...`` and renamed when complete, so a
folder named ``step-...`` is always whole. ``manifest.json`` lets :func:`verify` name the file
that was damaged afterwards. By default only the newest checkpoint of a run keeps the two
optimizer files (resuming needs them, evaluation does not); they are removed from the older
ones, and from their manifests, once a newer checkpoint is complete.
"""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

import torch

from cliport.errors import CliportError

__all__ = [
    "CheckpointError",
    "atomic_write_bytes",
    "atomic_write_json",
    "read_json",
    "step_dirname",
    "list_checkpoints",
    "resolve",
    "verify",
    "save_checkpoint",
    "strip_optimizer",
    "has_optimizer",
    "OPTIMIZER_FILES",
    "latest_for_resume",
    "load_training_state",
    "optimizer_to_files",
    "optimizer_from_files",
    "torch_rng_to_json",
    "torch_rng_from_json",
]

STEP_RE = re.compile(r"^step-(\d{7,})$")
#: The optimizer state of a checkpoint: needed to resume training, not to evaluate.
OPTIMIZER_FILES = ("optimizer.safetensors", "optimizer.json")


class CheckpointError(CliportError, RuntimeError):
    """A checkpoint is missing, incomplete or damaged. The message names the file."""


# ----------------------------------------------------------------------------- atomic files

from cliport.io import atomic_write_bytes, atomic_write_json, fsync_dir as _fsync_dir  # noqa: E402, F401  (shared helpers)
from cliport.io import file_record_mismatch, file_sha256, read_json as _read_json  # noqa: E402


def read_json(path: str | os.PathLike) -> Any:
    """``cliport.io.read_json`` raising ``CheckpointError`` (naming the file) when it is missing or invalid."""
    return _read_json(path, error=CheckpointError)


def file_records(folder: Path) -> dict:
    """``{name: {"size", "sha256"}}`` of the files of a checkpoint folder (its manifest's
    ``files``), each flushed to disk first; ``manifest.json`` itself is not listed."""
    files = {}
    for p in sorted(Path(folder).iterdir()):
        if p.is_file() and p.name != "manifest.json":
            with open(p, "rb") as f:
                os.fsync(f.fileno())
            files[p.name] = {"size": p.stat().st_size, "sha256": file_sha256(p)}
    return files


# ----------------------------------------------------------------------------- RNG states


def torch_rng_to_json(state: torch.Tensor) -> list[int]:
    return state.to(torch.uint8).tolist()


def torch_rng_from_json(values: list[int]) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.uint8)


# ----------------------------------------------------------------------------- optimizer


def optimizer_to_files(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Split ``optimizer.state_dict()`` into named tensors (for safetensors) and JSON data."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    state_meta: dict[str, dict] = {}
    for idx, entry in sd["state"].items():
        meta = {}
        for name, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{idx}.{name}"] = value.detach().cpu().contiguous()
                meta[name] = {"tensor": f"state.{idx}.{name}"}
            else:
                meta[name] = {"value": value}
        state_meta[str(idx)] = meta
    return tensors, {"type": type(optimizer).__name__, "param_groups": sd["param_groups"], "state": state_meta}


def optimizer_from_files(meta: dict, tensors: dict[str, torch.Tensor], where: str) -> dict:
    """Rebuild an optimizer state dict from :func:`optimizer_to_files` output."""
    try:
        state = {}
        for idx, entry in meta["state"].items():
            restored = {}
            for name, spec in entry.items():
                if "tensor" in spec:
                    key = spec["tensor"]
                    if key not in tensors:
                        raise CheckpointError(f"{where}: optimizer tensor {key!r} is missing")
                    restored[name] = tensors[key]
                else:
                    restored[name] = spec["value"]
            state[int(idx)] = restored
        return {"state": state, "param_groups": meta["param_groups"]}
    except (KeyError, TypeError, AttributeError) as e:
        raise CheckpointError(f"{where}: malformed optimizer state ({e!r})") from None


# ----------------------------------------------------------------------------- folders


def step_dirname(step: int) -> str:
    return f"step-{int(step):07d}"


def list_checkpoints(run_dir: str | os.PathLike) -> list[tuple[int, Path]]:
    """Complete checkpoints of a run, sorted by step: ``[(step, folder), ...]``."""
    ckdir = Path(run_dir) / "checkpoints"
    if not ckdir.is_dir():
        return []
    out = []
    for child in ckdir.iterdir():
        m = STEP_RE.match(child.name)
        if m and child.is_dir():
            out.append((int(m.group(1)), child))
    return sorted(out)


def resolve(run_dir: str | os.PathLike, which: str | int = "last") -> list[tuple[int, Path]]:
    """Checkpoints named by ``which``: ``last``, ``all``, a step number, or ``best`` (see
    :func:`cliport.evaluate.best_checkpoint`, which needs validation results; not handled here)."""
    run_dir = Path(run_dir)
    ckpts = list_checkpoints(run_dir)
    if not ckpts:
        raise CheckpointError(f"{run_dir / 'checkpoints'}: no checkpoints found")
    if which == "all":
        return ckpts
    if which == "last":
        pointer = run_dir / "checkpoints" / "last"
        if pointer.is_file():
            name = pointer.read_text().strip()
            m = STEP_RE.match(name)
            if m and (run_dir / "checkpoints" / name).is_dir():
                return [(int(m.group(1)), run_dir / "checkpoints" / name)]
        return [ckpts[-1]]
    try:
        step = int(which)
    except (TypeError, ValueError):
        raise CheckpointError(
            f"checkpoint {which!r}: expected 'last', 'all', 'best' or a step number") from None
    for s, path in ckpts:
        if s == step:
            return [(s, path)]
    have = ", ".join(str(s) for s, _ in ckpts)
    raise CheckpointError(f"{run_dir / 'checkpoints'}: no checkpoint at step {step} (have {have})")


def verify(folder: str | os.PathLike, only: tuple[str, ...] | list[str] | None = None) -> dict:
    """Check every file against ``manifest.json`` (or only the files named in ``only``: what
    evaluation needs, for instance); raise :class:`CheckpointError` naming the first damaged
    or missing file. Returns the manifest."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: checkpoint folder not found")
    manifest = read_json(folder / "manifest.json")
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict):
        raise CheckpointError(f"{folder / 'manifest.json'}: field 'files' missing or not a mapping")
    if only is not None:
        unlisted = [n for n in only if n not in files]
        if unlisted:
            raise CheckpointError(f"{folder / unlisted[0]}: not listed in {folder / 'manifest.json'}")
        files = {n: files[n] for n in only}
    for name, info in files.items():
        path = folder / name
        if not (isinstance(info, dict) and isinstance(info.get("size"), int) and isinstance(info.get("sha256"), str)):
            raise CheckpointError(f"{folder / 'manifest.json'}: entry 'files.{name}' needs an integer 'size' and a "
                                  "'sha256'")
        problem = file_record_mismatch(path, info, "the manifest")
        if problem == "missing":
            raise CheckpointError(f"{path}: file listed in the manifest is missing")
        if problem is not None:
            raise CheckpointError(f"{path}: damaged checkpoint file ({problem})")
    return manifest


def strip_optimizer(folder: str | os.PathLike) -> bool:
    """Remove the optimizer state from a complete checkpoint folder, keeping what evaluation
    needs (weights, spec, state). The manifest is rewritten first, so a kill in between leaves
    only unlisted files behind. Returns whether anything was removed."""
    folder = Path(folder)
    mpath = folder / "manifest.json"
    manifest = read_json(mpath)
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict):
        raise CheckpointError(f"{mpath}: field 'files' missing or not a mapping")
    listed = [n for n in OPTIMIZER_FILES if n in files]
    if listed:
        manifest["files"] = {k: v for k, v in files.items() if k not in OPTIMIZER_FILES}
        manifest["optimizer"] = "removed (only the newest checkpoint of a run keeps the optimizer state)"
        atomic_write_json(mpath, manifest)
    present = [n for n in OPTIMIZER_FILES if (folder / n).exists()]
    for n in present:
        (folder / n).unlink()
    return bool(listed or present)


def has_optimizer(folder: str | os.PathLike) -> bool:
    files = read_json(Path(folder) / "manifest.json").get("files", {})
    return all(n in files for n in OPTIMIZER_FILES)


def save_checkpoint(run_dir: str | os.PathLike, step: int, policy, optimizer: torch.optim.Optimizer,
                    state: dict, kind: str = "checkpoints", keep_optimizer: str = "last") -> Path:
    """Write a complete checkpoint for ``step`` and point ``last`` at it. Returns the folder.

    ``state`` is JSON data (RNG states, arguments); ``step`` is added to it. ``kind`` is the
    folder under ``run_dir``: ``checkpoints`` (kept, evaluated) or ``resume`` (a rolling
    checkpoint only for resuming; older ones are removed once the new one is complete).
    ``keep_optimizer``: ``last`` removes the optimizer state (two thirds of a checkpoint) from
    every older checkpoint once this one is complete, since resuming only needs the newest;
    ``all`` keeps it everywhere. Rolling checkpoints older than this one are removed either way.
    """
    if keep_optimizer not in ("last", "all"):
        raise ValueError(f"keep_optimizer: expected 'last' or 'all', got {keep_optimizer!r}")
    from cliport.io import atomic_save_tensors
    from cliport.saving import save

    ckdir = Path(run_dir) / kind
    ckdir.mkdir(parents=True, exist_ok=True)
    final = ckdir / step_dirname(step)
    tmp = ckdir / f".tmp-{step_dirname(step)}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    save(policy, tmp)
    tensors, meta = optimizer_to_files(optimizer)
    atomic_save_tensors(tmp / "optimizer.safetensors", tensors)  # streamed, with open()'s file mode
    (tmp / "optimizer.json").write_text(json.dumps(meta, indent=1))
    (tmp / "state.json").write_text(json.dumps({"step": int(step), **state}))
    files = file_records(tmp)
    (tmp / "manifest.json").write_text(json.dumps({"step": int(step), "files": files}, indent=1))
    with open(tmp / "manifest.json", "rb") as f:
        os.fsync(f.fileno())
    _fsync_dir(tmp)
    if final.exists():  # an earlier run saved this step: replace it whole
        old = ckdir / f".old-{final.name}-{os.getpid()}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    _fsync_dir(ckdir)
    atomic_write_bytes(ckdir / "last", (final.name + "\n").encode())
    rdir = Path(run_dir) / "resume"
    if rdir.is_dir():  # rolling checkpoints older than this one are never resumed from again
        for child in rdir.iterdir():
            m = STEP_RE.match(child.name)
            if child.is_dir() and m and child != final and (kind == "resume" or int(m.group(1)) <= int(step)):
                shutil.rmtree(child, ignore_errors=True)
    if keep_optimizer == "last":
        for _, older in list_checkpoints(run_dir):
            if older != final:
                strip_optimizer(older)
    return final


def latest_for_resume(run_dir: str | os.PathLike) -> tuple[int, Path] | None:
    """The newest complete checkpoint to resume from: the newer of ``checkpoints/last`` and the
    rolling ``resume/`` checkpoint; None when the run has neither."""
    run_dir = Path(run_dir)
    found = []
    if list_checkpoints(run_dir):
        found.extend(resolve(run_dir, "last"))
    rdir = run_dir / "resume"
    if rdir.is_dir():
        for child in rdir.iterdir():
            m = STEP_RE.match(child.name)
            if m and child.is_dir():
                found.append((int(m.group(1)), child))
    return max(found, key=lambda x: x[0]) if found else None


def load_training_state(folder: str | os.PathLike) -> dict:
    """Verify a checkpoint and read what resuming needs: ``state`` (state.json), the optimizer
    state dict, and the folder (for ``cliport.load``)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(folder)
    manifest = verify(folder)
    if not all(n in manifest["files"] for n in OPTIMIZER_FILES):
        raise CheckpointError(
            f"{folder}: holds no optimizer state, so training cannot resume from it (only the newest "
            "checkpoint of a run keeps it; train with --keep-optimizer all to keep it in every checkpoint)")
    state = read_json(folder / "state.json")
    meta = read_json(folder / "optimizer.json")
    try:
        tensors = load_file(str(folder / "optimizer.safetensors"))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{folder / 'optimizer.safetensors'}: cannot read ({e})") from None
    return {"state": state, "optimizer": optimizer_from_files(meta, tensors, str(folder / "optimizer.json")),
            "folder": folder}
