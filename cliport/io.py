"""Saving and loading policies (safetensors weights + the resolved spec as JSON) and atomic writes."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # torch is imported where it is used, so `import cliport` stays light
    import torch

WEIGHTS_FILE = "weights.safetensors"
SPEC_FILE = "spec.json"
FORMAT = "cliport-policy/1"


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a folder's entries (a rename into it) to disk where the platform allows it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # platforms without directory file descriptors
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on folders; the rename itself is atomic
        return
    finally:
        os.close(fd)


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: Read once at import (reading it means setting it, which is not thread-safe later on).
_UMASK = _current_umask()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one.

    The temporary file is ``.NAME.*.tmp`` in the same folder (fsynced, then renamed).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if hasattr(os, "fchmod"):  # mkstemp makes the file 0600; give it the mode open() would
            os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None


def atomic_save_tensors(path: str | os.PathLike, tensors: "dict[str, torch.Tensor]",
                        metadata: dict[str, str] | None = None) -> dict:
    """Write ``tensors`` as a safetensors file atomically, streamed to disk (no in-memory copy
    of the file, which for CLIPort's 1.1 GB of weights would double the memory at every
    checkpoint). Returns ``{"size", "sha256"}`` of the written file."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata=metadata)
        # mkstemp, and safetensors itself, make the file 0600; give it the mode open() would
        os.chmod(tmp, 0o666 & ~_UMASK)
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        record = {"size": os.path.getsize(tmp), "sha256": file_sha256(tmp)}
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return record


def save(policy: "torch.nn.Module", directory: str | os.PathLike) -> Path:
    """Write the policy's weights (trainable parts and buffers; frozen shared encoders are not
    part of its state) as safetensors, and its resolved spec as JSON, into ``directory``."""
    from cliport import __version__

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


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weights file not found")
    size = path.stat().st_size
    if record.get("size") is not None and size != record["size"]:
        raise ValueError(f"{path}: damaged weights file (size {size} bytes, {source.name} says {record['size']})")
    if file_sha256(path) != record["sha256"]:
        raise ValueError(f"{path}: damaged weights file (SHA-256 does not match the one in {source.name})")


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


def load(directory: str | os.PathLike, device: "str | torch.device" = "cpu", overrides=None) -> "torch.nn.Module":
    """Rebuild a policy from the spec saved beside its weights and load the weights.

    ``overrides`` (dotted ``key=value`` strings) may change how pretrained encoders are found
    (for example a local weights path), never the trained architecture. The weights file is
    checked against the size and SHA-256 recorded when it was saved before it is read.
    """
    from cliport import create_policy
    from cliport.specs import apply_overrides

    directory = Path(directory)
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


@contextlib.contextmanager
def quiet_native_output(fds: tuple[int, ...] = (1, 2)):
    """Send what native code prints to the file descriptors ``fds`` (stdout and stderr) to the
    null device inside the block; Python's own streams are flushed first.

    PyBullet and its EGL plugin print banners with C ``printf`` (some to a buffered stdout, so
    they would surface later, in the middle of a progress bar); C buffers are flushed into the
    null device before the descriptors are restored. Exceptions pass through unchanged.
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    saved = []
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
    except OSError:
        yield
        return
    try:
        for fd in fds:
            try:
                saved.append((fd, os.dup(fd)))
            except OSError:  # not open in this process
                continue
            os.dup2(devnull, fd)
        yield
    finally:
        _flush_c_stdio()
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


def _flush_c_stdio() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to flush (the descriptors are still restored)
        pass
