"""ImageNet ResNet50 (torchvision), the vision encoder of the RN50-BERT ablations.

``weights`` is a torchvision ``ResNet50_Weights`` name (``IMAGENET1K_V1``, what the paper's
RN50-BERT used, ``IMAGENET1K_V2`` or ``DEFAULT``; case-insensitive) fetched through torchvision's
own cache (``torch.hub.get_dir()/checkpoints``), a local state-dict file, or ``None`` for random
initialisation (the "untrained" variant).

The encoder keeps the ResNet as one child, so a decoder that names its own stages ``layer1`` ..
``layer3`` cannot replace the backbone's layers (the released RN50-BERT code had that bug).
"""
from __future__ import annotations

import os
import urllib.error
import warnings
from typing import Literal

import torch
from torch import nn

from cliport.registry import VISION_ENCODERS, SpecError, join_path

from .backbone import check_rgb
from .shared import (
    FrozenHolder,
    WeightsNotFoundError,
    is_offline,
    read_state_dict,
    seeded_init,
    shared_model,
    source_id,
    spec_option_path,
)

__all__ = ["ImageNetRN50", "IMAGENET_MEAN", "IMAGENET_STD", "load_resnet50", "resnet50_weight_names"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_FAMILY = "torchvision:resnet50"
# torchvision's ResNet50_Weights names, to validate specs without importing torchvision.models.
_KNOWN_NAMES = ("IMAGENET1K_V1", "IMAGENET1K_V2", "DEFAULT")


def resnet50_weight_names() -> list[str]:
    from torchvision.models import ResNet50_Weights

    return list(ResNet50_Weights.__members__)


def _weights_enum(name: str):
    from torchvision.models import ResNet50_Weights

    members = ResNet50_Weights.__members__
    return members.get(name) or members.get(name.upper())


def download_torchvision(model: str, enum, how: str) -> dict[str, torch.Tensor]:
    """The state dict of torchvision weights ``enum`` of ``model``, from torchvision's cache or
    downloaded there; :class:`WeightsNotFoundError` (with ``how`` to get them) when neither works,
    at once when offline mode (HF_HUB_OFFLINE) forbids downloading."""
    cache_dir = os.path.join(torch.hub.get_dir(), "checkpoints")
    filename = os.path.basename(enum.url)
    missing = f"torchvision {model} weights {enum.name} ({filename}) are not in torchvision's cache {cache_dir}"
    if not os.path.isfile(os.path.join(cache_dir, filename)) and is_offline():
        raise WeightsNotFoundError(f"{missing} and offline mode (HF_HUB_OFFLINE) forbids downloading them from "
                                   f"{enum.url}. {how}")
    try:
        return enum.get_state_dict(progress=False, check_hash=True)
    except (urllib.error.URLError, ConnectionError, TimeoutError, OSError) as err:
        raise WeightsNotFoundError(f"{missing} and could not be downloaded from {enum.url} ({err}). {how}") from None


def _download(enum) -> dict[str, torch.Tensor]:
    return download_torchvision("ResNet50", enum, (
        f"Download it once with network access (python -c \"import torchvision; "
        f"torchvision.models.resnet50(weights='{enum.name}')\"), or set the spec option "
        f"'{spec_option_path('weights')}' to a local ResNet50 state-dict file (.safetensors, .pt, .pth)."))


def _load_into(model: nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    result = model.load_state_dict(state, strict=False)
    if result.unexpected_keys or result.missing_keys:
        raise ValueError(
            f"{where}: not a torchvision ResNet50 state dict (missing {result.missing_keys[:5]}, "
            f"unexpected {result.unexpected_keys[:5]})"
        )


def load_resnet50(weights: str | None, *, seeded: bool = False) -> nn.Module:
    """A torchvision ResNet50 without its classifier (``fc`` is an Identity), CPU, float32, eval."""
    from torchvision.models import resnet50

    if weights is None:
        model = seeded_init(lambda: resnet50(weights=None)) if seeded else resnet50(weights=None)
        model.fc = nn.Identity()
        return model.eval()
    model = resnet50(weights=None)
    model.fc = nn.Identity()
    if os.path.isfile(weights):
        _load_into(model, read_state_dict(weights), weights)
        return model.eval()
    enum = _weights_enum(weights)
    if enum is None:
        raise FileNotFoundError(
            f"{spec_option_path('weights')}: {weights!r} is neither a torchvision ResNet50 weights name "
            f"({', '.join(resnet50_weight_names())}) nor an existing file"
        )
    _load_into(model, _download(enum), f"torchvision {enum.name}")
    return model.eval()


def _validate(resolved: dict, path: str) -> None:
    weights = resolved.get("weights")
    if weights is None or weights.upper() in _KNOWN_NAMES or os.path.isfile(weights) or _weights_enum(weights):
        return
    raise SpecError(
        join_path(path, "weights"),
        f"{weights!r} is neither a torchvision ResNet50 weights name ({', '.join(resnet50_weight_names())}) "
        f"nor an existing file",
    )


def _resnet_trunk(m: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
    x = m.maxpool(m.relu(m.bn1(m.conv1(x))))
    feats = [x]
    for layer in (m.layer1, m.layer2, m.layer3, m.layer4):
        x = layer(x)
        feats.append(x)
    return feats


@VISION_ENCODERS.register("imagenet_rn50")
class ImageNetRN50(FrozenHolder):
    """torchvision ResNet50 trunk: ``[stem (after maxpool), layer1, layer2, layer3, layer4]`` at
    strides 4, 4, 8, 16, 32 with :attr:`out_channels` ``[64, 256, 512, 1024, 2048]``.

    :attr:`mean`/:attr:`std` are ImageNet's (the statistics the weights were trained with); the
    stream's ``normalize`` option decides what the input is normalised with (``rn50_bert`` uses
    ``clip``, what the original fed this network; ``encoder`` uses these). ``normalization`` is
    accepted only so that specs saved before it was removed still load: it never had an effect
    and is ignored (with a warning). ``bn_stats: update`` reproduces the original's BatchNorm
    statistics drift (see ``clip_rn50``). The same network is ``torchvision`` with
    ``model: resnet50``.
    """

    validate_spec = staticmethod(_validate)

    def __init__(
        self,
        *,
        weights: str | None = "IMAGENET1K_V1",
        frozen: bool = True,
        normalization: Literal["imagenet", "clip"] | None = None,
        bn_stats: Literal["frozen", "update"] = "frozen",
    ):
        super().__init__()
        self.weights = weights
        self.frozen = frozen
        self.bn_stats = bn_stats
        if normalization is not None:
            warnings.warn(
                f"{spec_option_path('normalization')} is ignored (it never changed the input statistics); the input "
                f"normalisation is the stream's 'normalize' option (clip, imagenet or encoder)", UserWarning, stacklevel=2)
        self.mean, self.std = IMAGENET_MEAN, IMAGENET_STD
        if frozen and bn_stats == "frozen":
            enum = _weights_enum(weights) if weights is not None and not os.path.isfile(weights) else None
            source = ("name", enum.name) if enum is not None else source_id(weights)
            self._hold(shared_model(_FAMILY, source, lambda: load_resnet50(weights, seeded=True), device="cpu"))
            net = self.shared
        else:
            self._hold(None)
            self.resnet = load_resnet50(weights)
            if frozen:  # bn_stats: update (the original): private copy, BatchNorm follows .train()
                self.resnet.requires_grad_(False)
            net = self.resnet
        self.out_channels = [net.bn1.num_features] + [layer[-1].bn3.num_features for layer in
                                                       (net.layer1, net.layer2, net.layer3, net.layer4)]
        self.strides = [4, 4, 8, 16, 32]

    @property
    def backbone(self) -> nn.Module:
        return self.shared if self.shared_entry is not None else self.resnet

    def forward(self, rgb: torch.Tensor) -> list[torch.Tensor]:
        check_rgb(rgb, type(self).__name__)
        net = self.backbone
        x = rgb.to(net.conv1.weight.dtype)
        if self.frozen:
            with torch.no_grad():
                feats = _resnet_trunk(net, x)
        else:
            feats = _resnet_trunk(net, x)
        return [f.float() for f in feats]

    def extra_repr(self) -> str:
        return f"weights={self.weights!r}, frozen={self.frozen}, bn_stats={self.bn_stats!r}"
