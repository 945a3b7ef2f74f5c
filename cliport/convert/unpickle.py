"""Reading pickles written by other code without running any of it.

Checkpoints (``torch.save`` zip archives, the released Lightning ``.ckpt`` files) are read by
:func:`read_torch_checkpoint` with ``torch.load(weights_only=True, mmap=True)``: torch's own
restricted unpickler rebuilds the tensors as views of the memory-mapped file (no copy of a
storage is made, so a 1.6 GB checkpoint is not held in memory), and the classes the file refers
to that torch does not allow (Lightning's callbacks and hyper-parameter containers, found first
with ``torch.serialization.get_unsafe_globals_in_checkpoint``) are allowed for that one load as
inert :class:`Placeholder` types under their names, so no foreign module is imported. Instances
of them are created without running their code (``NEWOBJ``, ``BUILD`` only record arguments and
state); a pickle that *calls* anything outside a short list of known reconstructors (``REDUCE``
on, say, ``os.system``) is refused with :class:`UnsafePickleError` naming the file and the
callable, whether our placeholders or torch's reader refuse it.

The original datasets are plain pickles of numpy arrays, which torch's reader does not rebuild:
they keep :class:`RestrictedUnpickler`, read by :func:`restricted_load` with the same rules;
with ``data_only=True`` the rules are stricter still: the file may hold numpy arrays and
scalars, lists, dicts, tuples, numbers, strings, bytes and None, and a reference to anything
else, called or not, is refused (no placeholders are made).
"""
from __future__ import annotations

import _compat_pickle
import io
import os
import pickle
import re
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch

from cliport.errors import CliportError

__all__ = [
    "UnsafePickleError",
    "DamagedFileError",
    "Placeholder",
    "RestrictedUnpickler",
    "restricted_load",
    "restricted_loads",
    "Checkpoint",
    "read_torch_checkpoint",
    "to_plain",
]


class UnsafePickleError(CliportError, pickle.UnpicklingError):
    """The pickle asks to call something this reader does not run."""


class DamagedFileError(CliportError, ValueError):
    """The file is truncated, damaged or not in the expected format. The message names it."""


# ----------------------------------------------------------------------------- placeholders


class _PlaceholderMeta(type):
    """Metaclass of placeholder types: calling one (``REDUCE``) records the call, never runs it."""

    def __call__(cls, *args, **kwargs):
        obj = cls.__new__(cls, *args)
        obj._call_args = args
        return obj

    def __repr__(cls) -> str:
        return f"<placeholder for class {cls._qualified}>"

    def __reduce__(cls):  # placeholders are never pickled again
        raise TypeError(f"placeholder {cls._qualified} cannot be pickled")


class Placeholder(metaclass=_PlaceholderMeta):
    """Inert stand-in for an instance of a class the reader does not import.

    ``_qualified`` is ``module.name`` of the original class; ``_new_args``/``_call_args`` the
    constructor arguments recorded from the pickle, ``_state`` what ``BUILD`` would have set,
    ``_items``/``_list`` what ``SETITEMS``/``APPENDS`` would have added.
    """

    _qualified = "?"

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        object.__setattr__(obj, "_new_args", args)
        object.__setattr__(obj, "_state", None)
        object.__setattr__(obj, "_items", {})
        object.__setattr__(obj, "_list", [])
        object.__setattr__(obj, "_call_args", None)
        return obj

    def __init__(self, *args, **kwargs):  # never runs foreign code
        pass

    def __setstate__(self, state):
        object.__setattr__(self, "_state", state)

    def __setitem__(self, key, value):
        self._items[key] = value

    def append(self, value):
        self._list.append(value)

    def extend(self, values):
        self._list.extend(values)

    def __repr__(self) -> str:
        return f"<placeholder {type(self)._qualified}>"


_PLACEHOLDER_TYPES: dict[tuple[str, str], type] = {}


def placeholder_type(module: str, name: str) -> type:
    """The (cached) placeholder type standing for class ``module.name``."""
    key = (module, name)
    if key not in _PLACEHOLDER_TYPES:
        _PLACEHOLDER_TYPES[key] = _PlaceholderMeta(
            name, (Placeholder,), {"__module__": "cliport.convert.placeholders", "_qualified": f"{module}.{name}"})
    return _PLACEHOLDER_TYPES[key]


# ----------------------------------------------------------------------------- numpy


def _np_reconstruct(cls, shape, dtype_code):
    if cls is not np.ndarray:
        raise UnsafePickleError(f"numpy _reconstruct of {cls!r} (only numpy.ndarray is rebuilt)")
    return np.ndarray.__new__(np.ndarray, shape, dtype_code)


def _np_dtype(obj, align=False, copy=False):
    if not isinstance(obj, str):
        raise UnsafePickleError(f"numpy.dtype({obj!r}): only dtype names are rebuilt")
    return np.dtype(obj, align, copy)


def _np_scalar(dtype, data=None):
    if not isinstance(dtype, np.dtype):
        raise UnsafePickleError(f"numpy scalar with dtype {dtype!r}")
    if dtype.hasobject:
        raise UnsafePickleError("numpy object scalars are not rebuilt")
    return np.frombuffer(data, dtype=dtype, count=1)[0]


def _np_frombuffer(buf, dtype, shape, order):
    """numpy's protocol-5 array path (``numpy._core.numeric._frombuffer``), rebuilt here."""
    if not isinstance(dtype, np.dtype) or dtype.hasobject or order not in ("C", "F"):
        raise UnsafePickleError(f"numpy _frombuffer with dtype {dtype!r}, order {order!r}")
    data = bytes(buf.raw() if isinstance(buf, pickle.PickleBuffer) else buf)
    return np.frombuffer(data, dtype=dtype).reshape(tuple(shape), order=order).copy(order=order)


def _reconstructor(cls, base, state=None):
    """``copyreg._reconstructor`` (protocol 0/1 instances): an inert placeholder instance."""
    if isinstance(cls, type) and issubclass(cls, Placeholder):
        return cls.__new__(cls)
    if cls in (OrderedDict, dict, list, set):
        return cls()
    raise UnsafePickleError(f"copyreg._reconstructor of {cls!r}")


def _codecs_encode(text, encoding="utf-8"):
    """How protocol 2 pickles spell ``bytes`` (``_codecs.encode(str, 'latin1')``)."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1", "utf-8", "utf8"):
        raise UnsafePickleError(f"_codecs.encode({type(text).__name__}, {encoding!r})")
    return text.encode(encoding)


# Calls a pickle may make (REDUCE); everything is our own code or a constructor of plain data.
_SAFE_CALLS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytearray"): bytearray,
    ("builtins", "slice"): slice,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("_codecs", "encode"): _codecs_encode,
    ("numpy.core.multiarray", "_reconstruct"): _np_reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _np_reconstruct,
    ("numpy.core.multiarray", "scalar"): _np_scalar,
    ("numpy._core.multiarray", "scalar"): _np_scalar,
    ("numpy", "dtype"): _np_dtype,
    ("numpy.core.numeric", "_frombuffer"): _np_frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _np_frombuffer,
}
# Class objects a pickle may refer to as values (not call).
_SAFE_VALUES: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): np.ndarray,
    ("builtins", "object"): object,
}
# What a data file (``data_only``) may refer to: numpy's array, dtype and scalar reconstructors
# (both the ``numpy.core`` and the ``numpy._core`` spellings) and protocol 2's spelling of bytes.
_DATA_CALLS: dict[tuple[str, str], Any] = {
    key: value for key, value in _SAFE_CALLS.items() if key[0].split(".")[0] in ("numpy", "_codecs")
}
_DATA_VALUES: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray}
# Framework packages whose classes are "called" in their pickles only to rebuild plain values
# (enums, flags); a call to one of them yields an inert placeholder, never runs it.
_INERT_CALL_PACKAGES = ("pytorch_lightning.", "lightning.", "lightning_fabric.", "omegaconf.", "torchmetrics.")


def _is_class_name(name: str) -> bool:
    return name[:1].isupper()


# ----------------------------------------------------------------------------- the unpickler


class RestrictedUnpickler(pickle.Unpickler):
    """A :class:`pickle.Unpickler` that never imports or runs code named by the pickle.

    ``data_only``: resolve only numpy's reconstructors (see :data:`_DATA_CALLS`); any other
    global is refused when the pickle names it. Persistent ids (the storages of a ``torch.save``
    archive, which :func:`read_torch_checkpoint` reads) are always refused.
    """

    def __init__(self, file: BinaryIO, *, source: str = "<pickle>", data_only: bool = False):
        super().__init__(file)
        self.source = source
        self.data_only = data_only

    def find_class(self, module: str, name: str):
        module, name = _py3_name(module, name)
        key = (module, name)
        if self.data_only:
            if key in _DATA_CALLS:
                return _DATA_CALLS[key]
            if key in _DATA_VALUES:
                return _DATA_VALUES[key]
            raise UnsafePickleError(
                f"{self.source}: the pickle refers to {module}.{name}, which this reader never imports or runs; "
                f"the file is refused (a data file may hold only numpy arrays and scalars, lists, dicts, tuples, "
                f"numbers, strings and None)")
        if key in _SAFE_CALLS:
            return _SAFE_CALLS[key]
        if key in _SAFE_VALUES:
            return _SAFE_VALUES[key]
        return _stand_in(module, name, self.source)[0]

    def persistent_load(self, pid):
        kind = "data file" if self.data_only else "plain pickle (a checkpoint is read by read_torch_checkpoint)"
        raise UnsafePickleError(f"{self.source}: the pickle refers to external storage {pid!r}; a {kind} "
                                f"is self-contained, so it is refused")


def _py3_name(module: str, name: str) -> tuple[str, str]:
    """Python 2 names (protocol < 3 pickles, e.g. torch.save's protocol 2): ``__builtin__.set``."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


def _stand_in(module: str, name: str, source: str) -> tuple[Any, bool]:
    """What a global outside the known reconstructors resolves to, and whether it is a class:
    a placeholder type (inert for the known frameworks, refusing calls for other classes) or,
    for a lower-case global (a function), a reference that refuses to be called."""
    if _is_class_name(name.rpartition(".")[2]) or module.startswith(_INERT_CALL_PACKAGES):
        placeholder = placeholder_type(module, name)
        if module.startswith(_INERT_CALL_PACKAGES):
            return placeholder, True
        return _guarded_type(placeholder, source), True
    return _Refused(f"{module}.{name}", source), False


class _Refused:
    """A function reference. Using it as a value is harmless; calling it is refused."""

    def __init__(self, qualified: str, source: str):
        self.qualified, self.source = qualified, source

    def __call__(self, *args, **kwargs):
        raise UnsafePickleError(
            f"{self.source}: the pickle calls {self.qualified}, which this reader never runs; the file is "
            f"refused (only tensors, numpy arrays and plain containers are read)")

    def __repr__(self) -> str:
        return f"<refused function {self.qualified}>"


_GUARDED: dict[tuple[type, str], type] = {}


class _GuardedMeta(_PlaceholderMeta):
    """A class outside the known frameworks: as a value (a dict key) it stands for the class and
    ``NEWOBJ`` makes an inert instance, but calling it (``REDUCE``) is refused."""

    def __call__(cls, *args, **kwargs):
        raise UnsafePickleError(
            f"{cls._source}: the pickle calls {cls._qualified}(...), which this reader never runs; the file "
            f"is refused (only tensors, numpy arrays and plain containers are read)")


def _guarded_type(placeholder: type, source: str) -> type:
    key = (placeholder, source)
    if key not in _GUARDED:
        _GUARDED[key] = _GuardedMeta(placeholder.__name__, (placeholder,),
                                     {"__module__": placeholder.__module__, "_source": source,
                                      "_qualified": placeholder._qualified})
    return _GUARDED[key]


def restricted_loads(data: bytes, *, source: str = "<bytes>", data_only: bool = False) -> Any:
    return _run(RestrictedUnpickler(io.BytesIO(data), source=source, data_only=data_only), source)


def restricted_load(path: str | os.PathLike, *, data_only: bool = False) -> Any:
    """Read a plain pickle file (no tensors) with the restricted rules, streamed from the file
    (a pickle of large arrays is not held in memory twice). ``data_only``: see
    :class:`RestrictedUnpickler`."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    with f:
        return _run(RestrictedUnpickler(f, source=str(path), data_only=data_only), str(path))


def _run(unpickler: RestrictedUnpickler, source: str) -> Any:
    try:
        return unpickler.load()
    except UnsafePickleError as err:
        msg = str(err)
        raise UnsafePickleError(msg if msg.startswith(source) else f"{source}: {msg}") from None
    except EOFError:
        raise DamagedFileError(f"{source}: the pickle ends early (truncated file)") from None
    except (pickle.UnpicklingError, ValueError, TypeError, AttributeError, IndexError, KeyError) as err:
        raise DamagedFileError(f"{source}: not a readable pickle ({type(err).__name__}: {err})") from None


# ----------------------------------------------------------------------------- torch checkpoints


@dataclass(frozen=True)
class Checkpoint:
    """A ``torch.save`` archive read by :func:`read_torch_checkpoint`: the unpickled object (its
    tensors are views of the memory-mapped file) and the classes that became placeholders."""

    path: Path
    obj: Any
    placeholders: list[str]


def _numpy_globals() -> list[tuple[Any, str]]:
    """numpy arrays and scalars inside a checkpoint: torch's reader does not rebuild them; our
    checked reconstructors do, and numpy's own ``__setstate__`` fills arrays and dtypes."""
    pairs = [(fn, f"{m}.{n}") for (m, n), fn in _DATA_CALLS.items() if m != "_codecs"]
    pairs.append((np.ndarray, "numpy.ndarray"))
    for code in set(np.typecodes["All"]) - {"O"}:
        kind = type(np.dtype(code))
        pairs.append((kind, f"{kind.__module__}.{kind.__qualname__}"))
    return pairs


# Plain-data globals torch's reader does not allow by default; the rest of _SAFE_CALLS it has.
_CHECKPOINT_GLOBALS = [(frozenset, "builtins.frozenset"), (slice, "builtins.slice")] + _numpy_globals()
# Lightning's dict subclass of hyper-parameters: read as the dict it is (torch's reader fills
# only plain dicts).
_AS_DICT = ("pytorch_lightning.utilities.parsing.AttributeDict", "lightning_fabric.utilities.data.AttributeDict",
            "lightning.fabric.utilities.data.AttributeDict")
_ZIP_MAGIC = b"PK\x03\x04"


def read_torch_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a ``torch.save`` zip archive without running pickled code (see module docstring)."""
    path = Path(path)
    source = str(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except OSError as err:
        raise DamagedFileError(f"{path}: cannot be read ({err})") from None
    if head != _ZIP_MAGIC:
        raise DamagedFileError(
            f"{path}: not a PyTorch zip checkpoint (torch.save since PyTorch 1.6); legacy or other formats are "
            f"not read (re-save it with torch.save from a current PyTorch)")
    # torch's mapped reader does not check the entries' CRCs: a flipped byte inside a tensor would
    # load as a wrong weight, so every entry is checked first (one read of the file).
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise DamagedFileError(f"{path}: truncated or damaged checkpoint ({_first_line(err)})") from None
    if bad is not None:
        raise DamagedFileError(f"{path}: damaged checkpoint (entry {bad} fails its CRC check)")
    try:
        found = torch.serialization.get_unsafe_globals_in_checkpoint(source)
        allowed, placeholders = list(_CHECKPOINT_GLOBALS), []
        for full in sorted(set(found) - {name for _, name in _CHECKPOINT_GLOBALS}):
            module, name = _py3_name(*full.rsplit(".", 1))  # torch maps fewer Python 2 names
            if f"{module}.{name}" in _AS_DICT:
                allowed.append((dict, full))
                continue
            stand_in, is_class = _stand_in(module, name, source)
            allowed.append((stand_in, full))
            if is_class:
                placeholders.append(f"{module}.{name}")
        with torch.serialization.safe_globals(allowed):
            obj = torch.load(source, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as err:
        raise UnsafePickleError(_refusal_message(source, err)) from None
    except EOFError:
        raise DamagedFileError(f"{path}: the pickle ends early (truncated file)") from None
    except (RuntimeError, OSError, AssertionError) as err:
        raise DamagedFileError(f"{path}: truncated or damaged checkpoint ({_first_line(err)})") from None
    except (ValueError, TypeError, AttributeError, IndexError, KeyError) as err:
        raise DamagedFileError(f"{path}: not a readable checkpoint ({type(err).__name__}: {_first_line(err)})") from None
    return Checkpoint(path, obj, placeholders)


def _first_line(err: BaseException) -> str:
    return str(err).strip().split("\n", 1)[0]


def _refusal_message(source: str, err: pickle.UnpicklingError) -> str:
    """An :class:`UnsafePickleError` message for a load refused by our stand-ins or by torch's
    reader (which re-raises the original, kept as ``__context__``, with advice to trust the file)."""
    inner = err.__context__ if isinstance(err.__context__, pickle.UnpicklingError) else err
    if isinstance(inner, UnsafePickleError):
        msg = str(inner)
        return msg if msg.startswith(source) else f"{source}: {msg}"
    text = _first_line(inner).split(" Please use", 1)[0]  # not torch's advice to trust the file
    found = re.search(r"GLOBAL (\S+) (?:was not an allowed|whose module)", text) or re.search(
        r"(?:unrecognized function|but got) (.+)$", text)
    what = (f"refers to {found[1]}, which this reader never imports or runs" if found
            else "holds what torch's weights-only reader does not rebuild")
    return f"{source}: the pickle {what}; the file is refused (torch's weights-only reader: {text})"


def to_plain(obj: Any, depth: int = 0) -> Any:
    """A JSON-ready description of an unpickled object (placeholders by class name, tensors by
    shape and dtype)."""
    if depth > 20:
        return "..."
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, torch.Tensor):
        return {"tensor": list(obj.shape), "dtype": str(obj.dtype).replace("torch.", "")}
    if isinstance(obj, np.ndarray):
        return obj.tolist() if obj.size <= 16 else {"array": list(obj.shape), "dtype": str(obj.dtype)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, bytes):
        return f"<{len(obj)} bytes>"
    if isinstance(obj, dict):
        return {_plain_key(k): to_plain(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_plain(v, depth + 1) for v in obj]
    if isinstance(obj, type) and issubclass(obj, Placeholder):
        return f"<class {obj._qualified}>"
    if isinstance(obj, Placeholder):
        out: dict[str, Any] = {"class": type(obj)._qualified}
        if obj._state is not None:
            out["state"] = to_plain(obj._state, depth + 1)
        if obj._items:
            out["items"] = to_plain(obj._items, depth + 1)
        if obj._list:
            out["list"] = to_plain(obj._list, depth + 1)
        if obj._call_args:
            out["args"] = to_plain(list(obj._call_args), depth + 1)
        return out
    return repr(obj)


def _plain_key(key: Any) -> str:
    if isinstance(key, str):
        return key
    if isinstance(key, type) and issubclass(key, Placeholder):
        return key._qualified
    return repr(key)
