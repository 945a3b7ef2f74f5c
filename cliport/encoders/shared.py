"""One frozen copy of each pretrained model per process, and the instruction cache.

A frozen encoder (``frozen: true`` in its spec) does not own its backbone as a submodule. It
holds a :class:`SharedModel`, a plain object looked up by key ``(family, source, precision,
device)``, so that every stream naming the same encoder (pick, place key, place query; CLIP's
vision and text towers) uses one object. Because the backbone is not an ``nn.Module``
attribute it is absent from ``parameters()``, ``state_dict()`` and hence from the optimizer and
from checkpoints; ``.train()`` never reaches it, so it stays in eval mode (BatchNorm statistics
never drift). :class:`FrozenHolder` keeps an empty non-persistent buffer that ``.to(device)``,
``.cuda()``, ``.half()`` and friends move like any other: on its next use the holder swaps to
the shared copy for that device and dtype, creating it once if nobody else has.

Shared copies are held weakly: when the last encoder holding one has moved elsewhere (and been
used there) or is dropped, the copy is freed.
"""
from __future__ import annotations

import copy
import os
import threading
import weakref
from collections import OrderedDict
from typing import Any, Callable, Hashable, Iterable

import torch
from torch import nn

from cliport.errors import CliportError
from cliport.registry import current_path, join_path

__all__ = [
    "hf_cache_dir",
    "WeightsNotFoundError",
    "LRUCache",
    "Ref",
    "SharedModel",
    "FrozenHolder",
    "shared_model",
    "source_id",
    "seeded_init",
    "is_offline",
    "PRECISION_DTYPES",
    "RANDOM_INIT_SEED",
    "DEFAULT_CACHE_SIZE",
    "cached_rows",
    "live_shared_models",
    "spec_option_path",
    "read_state_dict",
    "check_texts",
]

#: ``precision`` option value -> torch dtype.
PRECISION_DTYPES: dict[str, torch.dtype] = {
    "fp32": torch.float32,
    "fp16": torch.float16,
    "bf16": torch.bfloat16,
}
_DTYPE_PRECISION = {v: k for k, v in PRECISION_DTYPES.items()}

#: Seed for frozen randomly initialised encoders (``weights: null, frozen: true``). Their
#: weights are not saved in checkpoints, so they must come out identical in every process.
RANDOM_INIT_SEED = 0

#: Distinct instructions kept per encoder and device.
DEFAULT_CACHE_SIZE = 4096


class WeightsNotFoundError(CliportError, FileNotFoundError):
    """Named pretrained weights are not in the local cache and cannot be downloaded."""


def hf_cache_dir() -> str:
    """The Hugging Face hub cache folder, for error messages (open_clip, timm and transformers
    all download there)."""
    try:
        from huggingface_hub import constants

        return str(constants.HF_HUB_CACHE)
    except ImportError:  # pragma: no cover - huggingface_hub ships with open_clip
        return "the Hugging Face hub cache"


def is_offline() -> bool:
    """Whether the Hugging Face offline switch (``HF_HUB_OFFLINE`` / ``TRANSFORMERS_OFFLINE``) is
    on. It is honoured for torchvision downloads as well, so one switch stops all downloads."""
    for name in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"):
        if os.environ.get(name, "").strip().upper() in {"1", "ON", "YES", "TRUE"}:
            return True
    try:
        from huggingface_hub import constants

        return bool(constants.HF_HUB_OFFLINE)
    except ImportError:  # pragma: no cover - huggingface_hub ships with open_clip
        return False


def source_id(weights: str | None, known_names: Iterable[str] = ()) -> tuple:
    """A hashable identity for a ``weights`` option: a library name, a local file or folder
    (resolved path, size and modification time, so an edited file is loaded again) or random."""
    if weights is None:
        return ("random", RANDOM_INIT_SEED)
    if weights in set(known_names) or not os.path.exists(weights):
        return ("name", weights)
    path = os.path.realpath(weights)
    st = os.stat(path)
    return ("file", path, st.st_size, st.st_mtime_ns)


def seeded_init(build: Callable[[], nn.Module], seed: int = RANDOM_INIT_SEED) -> nn.Module:
    """Run ``build`` (which initialises weights randomly) under a fixed seed, leaving the
    process's random state exactly as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


class OncePerProcess:
    """Objects built once per key in a process and shared after (tokenizers): ``get(key,
    build)`` returns the stored object, calling ``build()`` under the lock the first time."""

    def __init__(self):
        self._items: dict = {}
        self._lock = threading.Lock()

    def get(self, key, build: Callable[[], object]):
        with self._lock:
            if key not in self._items:
                self._items[key] = build()
            return self._items[key]

    def __contains__(self, key) -> bool:
        with self._lock:
            return key in self._items


class LRUCache:
    """A bounded least-recently-used mapping (thread-safe). ``misses`` counts insertions."""

    def __init__(self, maxsize: int = DEFAULT_CACHE_SIZE):
        if maxsize < 1:
            raise ValueError(f"cache size must be at least 1, got {maxsize}")
        self.maxsize = maxsize
        self._data: OrderedDict[Hashable, Any] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: Hashable, default: Any = None) -> Any:
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                self.hits += 1
                return self._data[key]
            return default

    def put(self, key: Hashable, value: Any) -> None:
        with self._lock:
            self._data[key] = value
            self._data.move_to_end(key)
            self.misses += 1
            while len(self._data) > self.maxsize:
                self._data.popitem(last=False)

    def __contains__(self, key: Hashable) -> bool:
        with self._lock:
            return key in self._data

    def __len__(self) -> int:
        with self._lock:
            return len(self._data)

    def clear(self) -> None:
        with self._lock:
            self._data.clear()

    def __deepcopy__(self, memo) -> "LRUCache":
        # Cached values are never modified in place, so a copy may share them.
        other = LRUCache(self.maxsize)
        with self._lock:
            other._data = OrderedDict(self._data)
        return other


class Ref:
    """Holds an object that copies of its owner share (a tokenizer): ``copy.deepcopy`` of the
    owning module keeps the same object instead of duplicating it."""

    __slots__ = ("value",)

    def __init__(self, value: Any):
        self.value = value

    def __deepcopy__(self, memo) -> "Ref":
        return self

    def __copy__(self) -> "Ref":
        return self


def _prepare_frozen(model: nn.Module) -> nn.Module:
    model.eval()
    model.requires_grad_(False)
    return model


class SharedModel:
    """One frozen model on one device in one precision, and the caches that go with it.

    ``family`` names the architecture and loader (``"open_clip:RN50-quickgelu"``), ``source`` the
    weights (see :func:`source_id`). ``build()`` returns the model on the CPU in float32;
    ``convert(model, dtype)`` casts it to a precision. Never construct directly: use
    :func:`shared_model`.
    """

    def __init__(self, key: tuple, model: nn.Module, build: Callable[[], nn.Module],
                 convert: Callable[[nn.Module, torch.dtype], None], device: torch.device, dtype: torch.dtype):
        self.key = key
        self.model = model
        self.build = build
        self.convert = convert
        self.device = device
        self.dtype = dtype
        self._caches: dict[str, LRUCache] = {}
        self._lock = threading.Lock()

    @property
    def family(self) -> str:
        return self.key[0]

    @property
    def source(self) -> tuple:
        return self.key[1]

    @property
    def precision(self) -> str:
        return self.key[2]

    def cache(self, name: str, maxsize: int = DEFAULT_CACHE_SIZE) -> LRUCache:
        """The cache called ``name`` that lives with this copy (per device, per precision)."""
        with self._lock:
            if name not in self._caches:
                self._caches[name] = LRUCache(maxsize)
            return self._caches[name]

    def ensure_eval(self) -> nn.Module:
        """The model, put back into eval mode should anyone have switched it."""
        if self.model.training:
            self.model.eval()
        return self.model

    def moved(self, device: torch.device, dtype: torch.dtype) -> "SharedModel":
        """The shared copy of the same weights on ``device`` in ``dtype``."""
        return shared_model(self.family, self.source, self.build, self.convert,
                            precision=_precision_of(dtype, self.family), device=device, template=self)

    # A deep copy of a module that holds a shared model (an EMA copy, a policy cloned for
    # evaluation) must share it, not duplicate it.
    def __deepcopy__(self, memo) -> "SharedModel":
        return self

    def __copy__(self) -> "SharedModel":
        return self

    def __repr__(self) -> str:
        return f"SharedModel({self.family}, {self.source}, {self.precision}, {self.device})"


_shared: "weakref.WeakValueDictionary[tuple, SharedModel]" = weakref.WeakValueDictionary()
_shared_lock = threading.RLock()


def _precision_of(dtype: torch.dtype, family: str) -> str:
    try:
        return _DTYPE_PRECISION[dtype]
    except KeyError:
        raise TypeError(
            f"frozen encoder {family}: cannot convert to {dtype}; supported dtypes are "
            f"float32, float16 and bfloat16 (spec option 'precision' where the encoder has one)"
        ) from None


def _normalise_device(device: torch.device | str) -> torch.device:
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    return device


def default_convert(model: nn.Module, dtype: torch.dtype) -> None:
    model.to(dtype=dtype)


def shared_model(family: str, source: tuple, build: Callable[[], nn.Module],
                 convert: Callable[[nn.Module, torch.dtype], None] = default_convert, *,
                 precision: str = "fp32", device: torch.device | str = "cpu",
                 template: SharedModel | None = None) -> SharedModel:
    """The process-wide frozen copy for ``(family, source, precision, device)``.

    Built on first use: from ``template`` (the same weights elsewhere) when only the device
    differs, else from ``build()`` cast by ``convert``. The copy is frozen: eval mode and
    ``requires_grad=False`` on every parameter.
    """
    if precision not in PRECISION_DTYPES:
        raise ValueError(f"{family}: precision must be one of {sorted(PRECISION_DTYPES)}, got {precision!r}")
    device = _normalise_device(device)
    key = (family, source, precision, str(device))
    dtype = PRECISION_DTYPES[precision]
    with _shared_lock:
        entry = _shared.get(key)
        if entry is not None:
            return entry
        if template is not None and template.dtype == dtype and template.device.type != "meta":
            model = copy.deepcopy(template.model).to(device)
        else:
            model = build()
            if dtype != torch.float32:
                convert(model, dtype)
            model.to(device)
        entry = SharedModel(key, _prepare_frozen(model), build, convert, device, dtype)
        _shared[key] = entry
        return entry


def live_shared_models() -> list[SharedModel]:
    """The shared copies alive in this process (for inspection and tests)."""
    with _shared_lock:
        return list(_shared.values())


class FrozenHolder(nn.Module):
    """Base class for encoders that may hold a shared frozen model (``self.frozen``).

    Subclasses call :meth:`_hold` with a :class:`SharedModel`; :attr:`shared` returns it (in eval
    mode). Moving the module (``to``, ``cuda``, ``cpu``, ``half``, ``float``, ``bfloat16``,
    ``to_empty``) moves an empty, non-persistent buffer with it, the anchor: the next use of
    :attr:`shared_entry` swaps in the shared copy for the anchor's device and dtype. The anchor
    is not in ``state_dict`` and is no parameter, so checkpoints and optimizers never see it.
    """

    _ANCHOR = "_shared_anchor"

    def _hold(self, entry: SharedModel | None) -> None:
        # Stored in __dict__ directly: a SharedModel is not a Module, so nn.Module never sees it.
        self.__dict__["_shared_entry"] = entry
        if entry is None:
            self._buffers.pop(self._ANCHOR, None)
        else:
            self.register_buffer(self._ANCHOR, torch.empty(0, dtype=entry.dtype, device=entry.device),
                                 persistent=False)

    @property
    def shared_entry(self) -> SharedModel | None:
        entry = self.__dict__.get("_shared_entry")
        anchor = self._buffers.get(self._ANCHOR)
        if entry is not None and anchor is not None and (anchor.device != entry.device or anchor.dtype != entry.dtype):
            entry = entry.moved(anchor.device, anchor.dtype)
            self.__dict__["_shared_entry"] = entry
        return entry

    @property
    def shared(self) -> nn.Module:
        entry = self.shared_entry
        if entry is None:
            raise AttributeError(f"{type(self).__name__} is not frozen; it holds no shared model")
        return entry.ensure_eval()


def spec_option_path(option: str) -> str:
    """The dotted spec path of ``option`` of the component being built (for error messages)."""
    return join_path(current_path(), option)


def hub_download_failed(subject: str, library: str, err: Exception, download: str, option: str,
                        alternative: str) -> WeightsNotFoundError:
    """The error for named weights (or a tokenizer, a config) that are neither in the Hugging
    Face hub cache nor downloadable: ``subject`` (e.g. "DistilBERT model 'distilbert-base-uncased'")
    was looked for by ``library`` in the cache folder and could not be downloaded (the first
    line of ``err``); the message gives the one-line ``download`` command to run with network
    access and the spec option (``option``, as a dotted path) to point at ``alternative``."""
    first = str(err).splitlines()[0] if str(err) else type(err).__name__
    return WeightsNotFoundError(
        f"{subject} is not available: {library} looks for it in the Hugging Face hub cache ({hf_cache_dir()}) "
        f"and could not download it ({first}). Download it once with network access (python -c \"{download}\"), "
        f"or set the spec option '{spec_option_path(option)}' to {alternative}"
    )


def cached_rows(cache: LRUCache, texts: list[str], encode_batch: Callable[[list[str]], list[tuple]],
                chunk: int = 64) -> list[tuple]:
    """Per-string results for ``texts``, encoding only the strings ``cache`` lacks (each distinct
    missing string once, in chunks of ``chunk``) and storing them."""
    found: dict[str, tuple] = {}
    missing: list[str] = []
    for text in dict.fromkeys(texts):
        row = cache.get(text)
        if row is None:
            missing.append(text)
        else:
            found[text] = row
    for start in range(0, len(missing), chunk):
        part = missing[start:start + chunk]
        rows = encode_batch(part)
        if len(rows) != len(part):  # pragma: no cover - a broken encode_batch
            raise RuntimeError(f"encoder returned {len(rows)} rows for {len(part)} strings")
        for text, row in zip(part, rows):
            cache.put(text, row)
            found[text] = row
    return [found[text] for text in texts]


def check_texts(texts, who: str) -> list[str]:
    """``texts`` as a list of strings, or a TypeError naming the encoder."""
    if isinstance(texts, str) or not isinstance(texts, (list, tuple)):
        raise TypeError(f"{who}.encode expects a list of instruction strings, got {type(texts).__name__}")
    for i, text in enumerate(texts):
        if not isinstance(text, str):
            raise TypeError(f"{who}.encode: item {i} is {type(text).__name__}, expected str")
    return list(texts)


def read_state_dict(path: str) -> dict[str, torch.Tensor]:
    """A state dict from ``path``: ``.safetensors``, or a torch file read with
    ``weights_only=True`` (a ``{"state_dict": ...}`` wrapper and ``module.`` prefixes are undone)."""
    try:
        if path.endswith(".safetensors"):
            from safetensors.torch import load_file

            state = load_file(path, device="cpu")
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path}: cannot read a state dict from it ({type(err).__name__}: {err})") from err
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: expected a state dict (a mapping of names to tensors)")
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    return state
