"""Any torchvision classification backbone as a vision encoder (``torchvision``).

Stages are found by the model's shape:

* ResNet-style models (``conv1 .. maxpool, layer1 .. layer4``: ResNets, ResNeXts, Wide ResNets):
  ``[stem (after maxpool), layer1, layer2, layer3, layer4]`` at strides 4, 4, 8, 16, 32. ImageNet
  RN50 (``imagenet_rn50``) is this case with ``model: resnet50``.
* Models with a ``features`` sequence (ConvNeXt, EfficientNet, MobileNet, VGG, DenseNet, ...): the
  output of the last layer of ``features`` at each stride.
* Anything else: name the graph nodes with ``return_nodes`` (through
  ``torchvision.models.feature_extraction.create_feature_extractor``).

``weights``: a name of the model's weights enum (``DEFAULT``, ``IMAGENET1K_V1``, ...; through
torchvision's cache, ``TORCH_HOME``), a local state-dict file, or ``None`` (random init).
``mean``/``std`` come from the weights' own transforms (ImageNet's when there are none).
"""
from __future__ import annotations

import os
from functools import lru_cache
from typing import Literal

import torch
from torch import nn

from cliport.registry import VISION_ENCODERS, SpecError, join_path

from .backbone import PyramidEncoder, check_model_name, meta_build, report_once
from .imagenet import IMAGENET_MEAN, IMAGENET_STD, _resnet_trunk, download_torchvision, load_resnet50
from .shared import read_state_dict, seeded_init, source_id, spec_option_path

__all__ = ["TorchvisionVision", "load_torchvision"]

_PROBE = 256


def _weights_enum(model: str, name: str | None):
    if name is None or os.path.isfile(name):
        return None
    from torchvision.models import get_model_weights

    try:
        enum = get_model_weights(model)
    except (ValueError, KeyError):
        return None
    members = enum.__members__
    return members.get(name) or members.get(name.upper())


def _weight_names(model: str) -> list[str]:
    from torchvision.models import get_model_weights

    try:
        return list(get_model_weights(model).__members__)
    except (ValueError, KeyError):
        return []


def _is_resnet(m: nn.Module) -> bool:
    return all(hasattr(m, a) for a in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"))


def _strip_classifier(m: nn.Module) -> nn.Module:
    for name in ("fc", "classifier", "head", "heads"):
        if isinstance(getattr(m, name, None), nn.Module):
            setattr(m, name, nn.Identity())
    return m


def _download(model: str, enum) -> dict[str, torch.Tensor]:
    return download_torchvision(model, enum, (
        f"Download it once with network access (python -c \"import torchvision; torchvision.models.get_model("
        f"'{model}', weights='{enum.name}')\"), or set the spec option '{spec_option_path('weights')}' to a local "
        f"state-dict file (.safetensors, .pt, .pth), or to null."))


def load_torchvision(model: str, weights: str | None, *, seeded: bool = False) -> nn.Module:
    """A torchvision model without its classifier, CPU, float32, eval."""
    if model == "resnet50":  # the very loader of imagenet_rn50, so both are one model
        return load_resnet50(weights, seeded=seeded)
    from torchvision.models import get_model

    if weights is None:
        report_once(("torchvision", model), f"torchvision {model}: random initialisation (weights: null)")
        build = lambda: get_model(model, weights=None)  # noqa: E731
        return _strip_classifier(seeded_init(build) if seeded else build()).eval()
    net = _strip_classifier(get_model(model, weights=None))
    if os.path.isfile(weights):
        state, where = read_state_dict(weights), weights
    else:
        enum = _weights_enum(model, weights)
        if enum is None:
            raise FileNotFoundError(f"{spec_option_path('weights')}: {weights!r} is neither a torchvision {model} weights "
                                    f"name ({', '.join(_weight_names(model))}) nor an existing file")
        state, where = _download(model, enum), f"torchvision {model} {enum.name}"
    own = net.state_dict()
    state = {k: v for k, v in state.items() if k in own or not k.startswith(("fc.", "classifier.", "head.", "heads."))}
    result = net.load_state_dict(state, strict=False)
    if result.unexpected_keys or result.missing_keys:
        raise ValueError(f"{where}: not a torchvision {model} state dict (missing {result.missing_keys[:5]}, "
                         f"unexpected {result.unexpected_keys[:5]})")
    return net.eval()


def _plan(net: nn.Module, return_nodes: tuple[str, ...] | None):
    if return_nodes:
        from torchvision.models.feature_extraction import create_feature_extractor

        return ("nodes", create_feature_extractor(net, list(return_nodes)))
    if _is_resnet(net):
        return ("resnet", None)
    features = getattr(net, "features", None)
    if isinstance(features, nn.Sequential):
        return ("features", None)
    raise SpecError(spec_option_path("model"), f"{type(net).__name__} has neither ResNet stages nor a 'features' "
                    f"sequence; name the feature nodes with the option 'return_nodes' "
                    f"(torchvision.models.feature_extraction.get_graph_node_names lists them)")


def _run(kind: str, net: nn.Module, extractor, take: list[int] | None, x: torch.Tensor) -> list[torch.Tensor]:
    if kind == "resnet":
        return _resnet_trunk(net, x)
    if kind == "nodes":
        return list(extractor(x).values())
    out = []
    for i, layer in enumerate(net.features):
        x = layer(x)
        if take is None or i in take:
            out.append(x)
        if take is not None and i >= take[-1]:
            break
    return out


@lru_cache(maxsize=64)
def _structure(model: str, return_nodes: tuple[str, ...] | None) -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...] | None]:
    """(strides, channels, kept ``features`` indices) from a meta-device build and probe."""
    from torchvision.models import get_model

    try:
        net = meta_build(lambda: _strip_classifier(get_model(model, weights=None)))
        probe = torch.empty(1, 3, _PROBE, _PROBE, device="meta")
    except (NotImplementedError, RuntimeError):  # builders that compute with tensors (RegNet): a real, small probe
        with torch.random.fork_rng(devices=[]):
            net = _strip_classifier(get_model(model, weights=None)).eval()
        probe = torch.zeros(1, 3, _PROBE, _PROBE)
    kind, extractor = _plan(net, return_nodes)
    with torch.no_grad():
        maps = _run(kind, net, extractor, None, probe)
    strides = [_PROBE // m.shape[-1] for m in maps]
    channels = [m.shape[1] for m in maps]
    if kind != "features":
        return tuple(strides), tuple(channels), None
    keep = [i for i in range(len(maps)) if i == len(maps) - 1 or strides[i + 1] != strides[i]]
    return tuple(strides[i] for i in keep), tuple(channels[i] for i in keep), tuple(keep)


@VISION_ENCODERS.register("torchvision")
class TorchvisionVision(PyramidEncoder):
    """A torchvision backbone as a multi-scale encoder (see the module docstring)."""

    _private = "resnet"

    def __init__(
        self,
        *,
        model: str = "resnet50",
        weights: str | None = "DEFAULT",
        frozen: bool = True,
        precision: Literal["fp32", "fp16", "bf16"] = "fp32",
        bn_stats: Literal["frozen", "update"] = "frozen",
        return_nodes: list[str] | None = None,
    ):
        super().__init__()
        self.model_name = model
        self.weights = weights
        enum = _weights_enum(model, weights)
        source = ("name", enum.name) if enum is not None else source_id(weights)
        nodes = tuple(return_nodes) if return_nodes else None
        net = self._setup(family=f"torchvision:{model}", source=source,
                          build=lambda: load_torchvision(model, weights, seeded=True),
                          frozen=frozen, precision=precision, bn_stats=bn_stats)
        self._nodes = nodes
        self.kind, extractor = _plan(net, nodes)
        # Not a child module: the traced extractor refers to the backbone's modules (the shared
        # copy's when frozen), so it is kept out of parameters() and rebuilt when the backbone moves.
        self.__dict__["_extractor"] = (id(net), extractor)
        strides, channels, self._take = _structure(model, nodes)
        self.strides, self.out_channels = list(strides), list(channels)
        transforms = (enum or _weights_enum(model, "DEFAULT"))
        try:
            t = transforms.transforms() if transforms is not None else None
            self.mean = tuple(float(v) for v in t.mean) if t is not None else IMAGENET_MEAN
            self.std = tuple(float(v) for v in t.std) if t is not None else IMAGENET_STD
        except AttributeError:
            self.mean, self.std = IMAGENET_MEAN, IMAGENET_STD

    @classmethod
    def validate_spec(cls, resolved: dict, path: str) -> None:
        from torchvision import models

        model = resolved["model"]
        check_model_name(model, models.list_models(module=models), "torchvision classification", path,
                         " (see torchvision.models.list_models())")
        weights = resolved.get("weights")
        if weights is not None and not os.path.isfile(weights) and _weights_enum(model, weights) is None:
            raise SpecError(join_path(path, "weights"),
                            f"{weights!r} is neither a torchvision {model} weights name "
                            f"({', '.join(_weight_names(model))}) nor an existing file; null gives random weights")
        try:
            _structure(model, tuple(resolved["return_nodes"]) if resolved.get("return_nodes") else None)
        except ValueError as err:
            raise SpecError(join_path(path, "return_nodes"), str(err).split(": ", 1)[-1]) from None

    @classmethod
    def spec_strides(cls, resolved: dict) -> list[int]:
        nodes = tuple(resolved["return_nodes"]) if resolved.get("return_nodes") else None
        return list(_structure(resolved["model"], nodes)[0])

    def _features(self, net: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
        owner, extractor = self.__dict__["_extractor"]
        if self.kind == "nodes" and owner != id(net):
            _, extractor = _plan(net, self._nodes)
            self.__dict__["_extractor"] = (id(net), extractor)
        return _run(self.kind, net, extractor, list(self._take) if self._take is not None else None, x)

    def extra_repr(self) -> str:
        return (f"model={self.model_name!r}, weights={self.weights!r}, frozen={self.frozen}, "
                f"bn_stats={self.bn_stats!r}, kind={self.kind!r}")
