"""Reading pickles written by other code without running any of it.

:class:`RestrictedUnpickler` rebuilds tensors, storages, numpy arrays and plain containers.
Any other class reference becomes an inert :class:`Placeholder` type (PyTorch Lightning keys
its callbacks by class objects; hyper-parameters may be OmegaConf objects): instances of it are
created without running their code (``NEWOBJ``, ``BUILD`` only record arguments and state).
A pickle that *calls* anything outside a short list of known reconstructors (``REDUCE`` on,
say, ``os.system``) is refused with :class:`UnsafePickleError` naming the file and the callable.

:func:`read_torch_checkpoint` reads a ``torch.save`` zip archive (``*/data.pkl`` plus one
entry per storage) with this unpickler; tensors come back as :class:`LazyTensor` references
whose bytes are read only when :meth:`LazyTensor.load` is called, so a 1.6 GB checkpoint is
not held in memory at once. :func:`restricted_load` reads a plain pickle file with the same
rules; with ``data_only=True`` (the original datasets) the rules are stricter still: the file
may hold numpy arrays and scalars, lists, dicts, tuples, numbers, strings, bytes and None, and
a reference to anything else, called or not, is refused (no placeholders are made).
"""
from __future__ import annotations

import _compat_pickle
import io
import os
import pickle
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch

from cliport.errors import CliportError

__all__ = [
    "UnsafePickleError",
    "DamagedFileError",
    "Placeholder",
    "LazyTensor",
    "RestrictedUnpickler",
    "restricted_load",
    "restricted_loads",
    "read_torch_checkpoint",
    "materialize",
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


# ----------------------------------------------------------------------------- tensors

_STORAGE_DTYPES = {
    "FloatStorage": torch.float32, "DoubleStorage": torch.float64, "HalfStorage": torch.float16,
    "BFloat16Storage": torch.bfloat16, "LongStorage": torch.int64, "IntStorage": torch.int32,
    "ShortStorage": torch.int16, "CharStorage": torch.int8, "ByteStorage": torch.uint8,
    "BoolStorage": torch.bool, "UntypedStorage": torch.uint8,
}


class _StorageType:
    """What ``torch.FloatStorage`` and friends resolve to: only their dtype is used."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]

    def __repr__(self) -> str:
        return f"torch.{self.name}"


class _Storage:
    """One storage entry of a zip checkpoint (read on demand)."""

    def __init__(self, reader: "_ZipReader | None", key: str, dtype: torch.dtype, numel: int):
        self.reader, self.key, self.dtype, self.numel = reader, key, dtype, int(numel)
        self._data: torch.Tensor | None = None

    def data(self) -> torch.Tensor:
        if self._data is not None:
            return self._data
        if self.reader is None:
            raise DamagedFileError(f"storage {self.key!r} has no archive to read from")
        raw = self.reader.read_storage(self.key)
        itemsize = torch.empty((), dtype=self.dtype).element_size()
        if len(raw) != self.numel * itemsize:
            raise DamagedFileError(
                f"{self.reader.path}: storage data/{self.key} has {len(raw)} bytes, the pickle says "
                f"{self.numel} x {itemsize} (truncated or damaged)")
        if not raw:
            return torch.empty(0, dtype=self.dtype)
        return torch.frombuffer(bytearray(raw), dtype=self.dtype)

    def keep(self) -> None:
        """Keep the bytes in memory (for storages shared by several tensors)."""
        self._data = self.data()


class LazyTensor:
    """A tensor of a checkpoint, described by its storage, offset, size and stride; its bytes
    are read by :meth:`load`."""

    def __init__(self, storage: _Storage, offset: int, size: tuple, stride: tuple):
        self.storage, self.offset = storage, int(offset)
        self.shape = tuple(int(s) for s in size)
        self.stride = tuple(int(s) for s in stride)
        self.dtype = storage.dtype
        if self.shape:
            last = self.offset + sum((n - 1) * s for n, s in zip(self.shape, self.stride)) if all(self.shape) else -1
        else:
            last = self.offset
        if last >= storage.numel:
            raise DamagedFileError(
                f"tensor of shape {self.shape} at offset {self.offset} runs past its storage "
                f"({storage.numel} elements)")

    def numel(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n

    def load(self) -> torch.Tensor:
        data = self.storage.data()
        return torch.as_strided(data, self.shape, self.stride, self.offset).clone()

    def __repr__(self) -> str:
        dims = "x".join(map(str, self.shape)) or "scalar"
        return f"LazyTensor({dims}, {str(self.dtype).replace('torch.', '')})"


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    if not isinstance(storage, _Storage):
        raise UnsafePickleError(f"_rebuild_tensor_v2 expects a storage, got {type(storage).__name__}")
    return LazyTensor(storage, storage_offset, tuple(size), tuple(stride))


def _rebuild_tensor(storage, storage_offset, size, stride):
    return _rebuild_tensor_v2(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
    if not isinstance(data, LazyTensor):
        raise UnsafePickleError(f"_rebuild_parameter expects a tensor, got {type(data).__name__}")
    return data


def _rebuild_from_type_v2(func, new_type, args, state):
    if func not in (_rebuild_tensor_v2, _rebuild_parameter, _rebuild_tensor):
        raise UnsafePickleError(f"_rebuild_from_type_v2 with {func!r} is not a tensor rebuild")
    if new_type not in (_TENSOR_TYPE, _PARAMETER_TYPE):
        raise UnsafePickleError(f"tensor subclass {new_type!r} is not supported")
    return func(*args)


_TENSOR_TYPE = placeholder_type("torch", "Tensor")
_PARAMETER_TYPE = placeholder_type("torch.nn.parameter", "Parameter")


def _torch_size(values=()):
    return tuple(values)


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
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
    ("torch", "Size"): _torch_size,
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
    ("torch", "Tensor"): _TENSOR_TYPE,
    ("torch.nn.parameter", "Parameter"): _PARAMETER_TYPE,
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
    global is refused when the pickle names it, and persistent ids (storages) are refused.
    """

    def __init__(self, file: BinaryIO, *, source: str = "<pickle>", storages: "_ZipReader | None" = None,
                 data_only: bool = False):
        super().__init__(file)
        self.source = source
        self.storages = storages
        self.data_only = data_only
        self.placeholders: set[str] = set()
        self._storage_cache: dict[str, _Storage] = {}

    def find_class(self, module: str, name: str):
        # Python 2 names (protocol < 3 pickles, e.g. torch.save's protocol 2): ``__builtin__.set``.
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        elif module in _compat_pickle.IMPORT_MAPPING:
            module = _compat_pickle.IMPORT_MAPPING[module]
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
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if module == "torch.storage" and name == "UntypedStorage":
            return _StorageType("UntypedStorage")
        if _is_class_name(name.rpartition(".")[2]) or module.startswith(_INERT_CALL_PACKAGES):
            self.placeholders.add(f"{module}.{name}")
            placeholder = placeholder_type(module, name)
            if module.startswith(_INERT_CALL_PACKAGES):
                return placeholder
            return _guarded_type(placeholder, self.source)
        # A lower-case global (a function): only allowed ones are ever resolved.
        return _Refused(f"{module}.{name}", self.source)

    def persistent_load(self, pid):
        if self.data_only:
            raise UnsafePickleError(f"{self.source}: the pickle refers to external storage {pid!r}; a data file "
                                    f"is self-contained, so it is refused")
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise UnsafePickleError(f"{self.source}: unsupported persistent id {pid!r}")
        _, storage_type, key, _location, numel = pid
        if not isinstance(storage_type, _StorageType):
            raise UnsafePickleError(f"{self.source}: storage of unknown type {storage_type!r}")
        key = str(key)
        if key not in self._storage_cache:
            self._storage_cache[key] = _Storage(self.storages, key, storage_type.dtype, numel)
        return self._storage_cache[key]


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
    except DamagedFileError:
        raise
    except EOFError:
        raise DamagedFileError(f"{source}: the pickle ends early (truncated file)") from None
    except (pickle.UnpicklingError, ValueError, TypeError, AttributeError, IndexError, KeyError) as err:
        raise DamagedFileError(f"{source}: not a readable pickle ({type(err).__name__}: {err})") from None


# ----------------------------------------------------------------------------- torch zip archives


class _ZipReader:
    def __init__(self, path: Path):
        self.path = path
        try:
            self.zip = zipfile.ZipFile(path)
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: file not found") from None
        except (zipfile.BadZipFile, OSError) as err:
            head = b""
            try:
                with open(path, "rb") as f:
                    head = f.read(4)
            except OSError:
                pass
            if head[:2] == b"PK":
                raise DamagedFileError(f"{path}: truncated or damaged zip archive ({err})") from None
            raise DamagedFileError(
                f"{path}: not a PyTorch zip checkpoint (torch.save since PyTorch 1.6); legacy or other formats "
                f"are not read ({err})") from None
        names = self.zip.namelist()
        pkl = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
        if not pkl:
            raise DamagedFileError(f"{path}: zip archive without a top-level */data.pkl (not a torch.save file)")
        self.pkl = pkl[0]
        self.prefix = self.pkl[: -len("data.pkl")]
        self.names = set(names)

    def read(self, name: str) -> bytes:
        try:
            return self.zip.read(name)
        except KeyError:
            raise DamagedFileError(f"{self.path}: entry {name} is missing from the archive") from None
        except (zipfile.BadZipFile, OSError, EOFError) as err:
            raise DamagedFileError(f"{self.path}: entry {name} is damaged or truncated ({err})") from None

    def read_storage(self, key: str) -> bytes:
        return self.read(f"{self.prefix}data/{key}")

    def close(self) -> None:
        self.zip.close()


class TorchCheckpoint:
    """The unpickled object of a ``torch.save`` archive (tensors as :class:`LazyTensor`) and the
    class names that became placeholders. Keep it open while tensors are loaded."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._reader = _ZipReader(self.path)
        byteorder = self._reader.prefix + "byteorder"
        if byteorder in self._reader.names and self._reader.read(byteorder).strip() not in (b"little", b""):
            raise DamagedFileError(f"{self.path}: big-endian checkpoints are not supported")
        unpickler = RestrictedUnpickler(io.BytesIO(self._reader.read(self._reader.pkl)), source=str(self.path),
                                        storages=self._reader)
        self.obj = _run(unpickler, str(self.path))
        self.placeholders = sorted(unpickler.placeholders)

    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> "TorchCheckpoint":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_torch_checkpoint(path: str | os.PathLike) -> TorchCheckpoint:
    """Open a ``torch.save`` zip archive without running pickled code (see module docstring)."""
    return TorchCheckpoint(path)


def materialize(obj: Any) -> Any:
    """``obj`` with every :class:`LazyTensor` loaded (containers copied)."""
    if isinstance(obj, LazyTensor):
        return obj.load()
    if isinstance(obj, dict):
        return type(obj)((k, materialize(v)) for k, v in obj.items()) if isinstance(obj, OrderedDict) else \
            {k: materialize(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [materialize(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(materialize(v) for v in obj)
    return obj


def to_plain(obj: Any, depth: int = 0) -> Any:
    """A JSON-ready description of an unpickled object (placeholders by class name, tensors by
    shape and dtype)."""
    if depth > 20:
        return "..."
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, LazyTensor):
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
