"""Atomic file writes, JSON and safetensors files, checksums, and quieting native output.

Policy save/load (spec + weights folders) is ``cliport.saving``; this module imports nothing
else of the package."""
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



def quiet_simulator_import() -> None:
    """Import PyBullet with the build banner it prints at import silenced (in a worker it would
    land in the middle of the parent's progress bar). Nothing happens if it is absent."""
    if "pybullet" in sys.modules:
        return
    try:
        with quiet_native_output():
            import pybullet  # noqa: F401
    except ImportError:
        pass


def _strict_loader():
    import yaml

    class StrictLoader(yaml.SafeLoader):
        """PyYAML's safe loader that refuses a mapping key given twice (PyYAML keeps the last)."""

    def construct_mapping(loader, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=True)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: let PyYAML raise its own error
                break
            if first is not None:
                raise yaml.constructor.ConstructorError(
                    f"while constructing a mapping (started at line {node.start_mark.line + 1})", node.start_mark,
                    f"duplicate key {key!r} (first given at line {first.line + 1})", key_node.start_mark)
            seen[key] = key_node.start_mark
        return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)

    StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, construct_mapping)
    return StrictLoader


def load_yaml(text: str) -> Any:
    """``yaml.safe_load`` that raises ``yaml.YAMLError`` on a duplicated mapping key, naming the
    line of both copies, instead of silently keeping the last one."""
    import yaml

    return yaml.load(text, Loader=_strict_loader())  # noqa: S506 (a SafeLoader subclass)


def _no_duplicate_pairs(pairs: list) -> dict:
    out = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        out[key] = value
    return out


def loads_json_strict(text: str) -> Any:
    """``json.loads`` that raises ``ValueError`` on a duplicated object key."""
    return json.loads(text, object_pairs_hook=_no_duplicate_pairs)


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


def atomic_write_json(path: str | os.PathLike, data: Any, *, indent: int = 2) -> None:
    """Write ``data`` as JSON (``indent`` spaces, a final newline) atomically."""
    atomic_write_text(path, json.dumps(data, indent=indent, sort_keys=False) + "\n")


def read_json(path: str | os.PathLike, *, error: type[Exception] | None = None) -> Any:
    """Parse a JSON file. A missing file raises ``FileNotFoundError`` and invalid JSON
    ``ValueError``, each naming the file; with ``error`` both raise that type instead (for
    example ``CheckpointError``)."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise (error or FileNotFoundError)(f"{path}: file not found") from None
    except json.JSONDecodeError as err:
        raise (error or ValueError)(f"{path}: not valid JSON ({err})") from None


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


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_record_mismatch(path: str | os.PathLike, record: dict, source: str = "the record") -> str | None:
    """How the file at ``path`` differs from its ``record`` (``{"size", "sha256"}``, as
    :func:`atomic_write_bytes` and the manifests keep them; a record without a size is checked
    on its hash only), in words that name ``source`` (where the record is kept): ``"missing"``,
    ``"size N bytes, SOURCE says M"``, ``"SHA-256 does not match SOURCE"``, or ``None`` when it
    matches. Callers raise their own errors with it."""
    path = Path(path)
    if not path.is_file():
        return "missing"
    size = path.stat().st_size
    if record.get("size") is not None and size != record["size"]:
        return f"size {size} bytes, {source} says {record['size']}"
    if file_sha256(path) != record.get("sha256"):
        return f"SHA-256 does not match {source}"
    return None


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
