"""What the library-backed vision encoders (``open_clip``, ``timm``, ``torchvision``) share.

* :class:`PyramidEncoder`: holds a backbone (one shared frozen copy per process, or a private
  copy when trainable or when ``bn_stats: update``), runs it under ``no_grad`` when frozen and
  returns float32 feature maps with their ``out_channels`` and ``strides``.
* :func:`check_model_name`: a ``SpecError`` with a did-you-mean for an unknown model name.
* :func:`meta_build`: build a model on the meta device (no memory, no weights) to read its
  structure at spec-validation time.
* :func:`quiet_logger`: silence a library's info/warning chatter while it builds a model (open_clip
  logs "Model initialized randomly" for every random init).
"""
from __future__ import annotations

import contextlib
import difflib
import logging
from typing import Callable, Iterable

import torch
from torch import nn

from cliport.registry import SpecError, join_path

from .shared import PRECISION_DTYPES, FrozenHolder, SharedModel, default_convert, shared_model

__all__ = ["PyramidEncoder", "check_model_name", "meta_build", "quiet_logger", "check_rgb"]

logger = logging.getLogger("cliport.encoders")
_reported: set[tuple] = set()


def report_once(key: tuple, message: str) -> None:
    """Log ``message`` at info level once per process for ``key``, at debug level afterwards."""
    if key in _reported:
        logger.debug(message)
    else:
        _reported.add(key)
        logger.info(message)


@contextlib.contextmanager
def quiet_logger(name: str):
    """Raise logger ``name`` to ERROR while the block runs (restored afterwards)."""
    log = logging.getLogger(name)
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def check_model_name(name: str, known: Iterable[str], library: str, path: str, how: str = "") -> None:
    known = list(known)
    if name in known:
        return
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    raise SpecError(join_path(path, "model"), f"{name!r} is not a {library} model{hint}{how}")


def meta_build(build: Callable[[], nn.Module]) -> nn.Module:
    """``build()`` with every tensor on the meta device: structure only, nothing allocated."""
    with torch.device("meta"), torch.random.fork_rng(devices=[]):
        return build()


def check_rgb(rgb: torch.Tensor, who: str) -> None:
    if not isinstance(rgb, torch.Tensor) or rgb.dim() != 4 or rgb.shape[1] != 3:
        shape = tuple(rgb.shape) if isinstance(rgb, torch.Tensor) else type(rgb).__name__
        raise ValueError(f"{who}.forward expects normalised RGB [N, 3, H, W], got {shape}")


def _first_dtype(module: nn.Module) -> torch.dtype:
    for p in module.parameters():
        if p.is_floating_point():
            return p.dtype
    return torch.float32


class PyramidEncoder(FrozenHolder):
    """Base of the library-backed vision encoders.

    Subclasses call :meth:`_setup` with the shared-model family/source and a loader, then
    :meth:`_features` computes the raw list of maps from ``self.net_input(rgb)``. Attributes:
    ``out_channels``, ``strides`` (one per map), ``mean``, ``std``.
    """

    #: private copy attribute name (the backbone's parameters live under it in state_dict)
    _private = "net"

    def _setup(self, *, family: str, source: tuple, build: Callable[[], nn.Module],
               convert: Callable[[nn.Module, torch.dtype], None] = default_convert, frozen: bool,
               precision: str, bn_stats: str, select: Callable[[nn.Module], nn.Module] = lambda m: m) -> nn.Module:
        """Hold the backbone; returns the module the encoder runs (``select`` of the loaded model)."""
        self.frozen = frozen
        self.precision = precision
        self.bn_stats = bn_stats
        self._select = select
        if frozen and bn_stats == "frozen":
            entry: SharedModel = shared_model(family, source, build, convert, precision=precision, device="cpu")
            self._hold(entry)
            return select(entry.model)
        self._hold(None)
        model = build()
        dtype = PRECISION_DTYPES[precision]
        if dtype != torch.float32:
            convert(model, dtype)
        net = select(model)
        if frozen:  # bn_stats: update (the original's behaviour): private copy, BatchNorm follows .train()
            net.requires_grad_(False)
        setattr(self, self._private, net)
        return net

    @property
    def backbone(self) -> nn.Module:
        """The backbone in use (the shared copy when frozen)."""
        if self.shared_entry is not None:
            return self._select(self.shared)
        return getattr(self, self._private)

    def _features(self, net: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _adapt(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """Trainable post-processing of the backbone's maps (the ViT pyramid); identity here."""
        return feats

    def forward(self, rgb: torch.Tensor) -> list[torch.Tensor]:
        check_rgb(rgb, type(self).__name__)
        net = self.backbone
        x = rgb.to(_first_dtype(net))
        if self.frozen:
            with torch.no_grad():
                feats = self._features(net, x)
        else:
            feats = self._features(net, x)
        return self._adapt([f.float() for f in feats])
