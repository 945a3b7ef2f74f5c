"""Any timm backbone as a vision encoder (``timm``).

Hierarchical models (ResNets, ConvNeXt, EfficientNet, RegNet, ...) are built with
``features_only=True`` and return the maps of ``out_indices`` (default: all of
``feature_info``) with the strides and channels timm reports. Plain ViTs (DeiT, DINOv2 with or
without registers, EVA, SigLIP towers, ...: every feature at one stride) are built as ordinary
models switched to dynamic image sizes, and the tokens of ``blocks`` go through the simple feature
pyramid of :mod:`cliport.encoders.vit`.

``weights``: ``pretrained`` (timm's default pretrained tag of ``model``, or the tag written after
a dot, ``vit_base_patch14_dinov2.lvd142m``; through timm's Hugging Face hub cache), a local
checkpoint file (loaded by timm as the pretrained file), or ``None`` (random init). ``mean`` and
``std`` come from the model's ``pretrained_cfg``.
"""
from __future__ import annotations

import os
from functools import lru_cache
from typing import Literal

import torch
from torch import nn

from cliport.registry import VISION_ENCODERS, SpecError, join_path

from .backbone import PyramidEncoder, check_model_name, meta_build, report_once
from .shared import WeightsNotFoundError, hf_cache_dir, seeded_init, source_id, spec_option_path
from .vit import SimpleFeaturePyramid, check_blocks, make_timm_vit_dynamic, timm_vit_tokens, vit_input

__all__ = ["TimmVision", "load_timm", "timm_plan"]


@lru_cache(maxsize=64)
def timm_plan(model: str) -> dict:
    """How a timm model is used, read from a meta-device build: ``{"kind": "vit", "depth", "dim",
    "patch"}`` or ``{"kind": "cnn", "strides", "channels"}``."""
    import timm

    plain = meta_build(lambda: timm.create_model(model, pretrained=False))
    info = getattr(plain, "feature_info", None) or []
    if hasattr(plain, "patch_embed") and hasattr(plain, "blocks") and len({f["reduction"] for f in info}) <= 1:
        return {"kind": "vit", "depth": len(plain.blocks), "dim": int(plain.embed_dim),
                "patch": tuple(plain.patch_embed.patch_size)}
    feats = meta_build(lambda: timm.create_model(model, pretrained=False, features_only=True))
    return {"kind": "cnn", "strides": tuple(feats.feature_info.reduction()),
            "channels": tuple(feats.feature_info.channels())}


def _known(model: str) -> bool:
    import timm

    return timm.is_model(model.split(".")[0]) or timm.is_model(model)


def load_timm(model: str, weights: str | None, *, features: bool, out_indices: tuple[int, ...] | None = None,
              seeded: bool = False) -> nn.Module:
    """A timm model on the CPU in float32 (eval): ``features_only`` for CNNs, a dynamic-size ViT otherwise."""
    import timm

    kwargs: dict = {"pretrained": weights is not None}
    if weights is not None and weights != "pretrained":
        if not os.path.isfile(weights):
            raise FileNotFoundError(f"{spec_option_path('weights')}: {weights!r} is neither 'pretrained' nor an existing file")
        kwargs["pretrained_cfg_overlay"] = {"file": weights}
    if features:
        kwargs["features_only"] = True
        if out_indices is not None:
            kwargs["out_indices"] = tuple(out_indices)
    else:
        kwargs["num_classes"] = 0

    def build():
        return timm.create_model(model, **kwargs)

    if weights is None:
        report_once(("timm", model), f"timm {model}: random initialisation (weights: null)")
        net = seeded_init(build) if seeded else build()
    elif weights == "pretrained":
        try:
            net = build()
        except (RuntimeError, OSError, ValueError) as err:
            raise WeightsNotFoundError(
                f"timm {model} pretrained weights are not available: timm looks for them in the Hugging Face hub "
                f"cache ({hf_cache_dir()}) and could not download them ({str(err).splitlines()[0]}). Download them "
                f"once with network access (python -c \"import timm; timm.create_model('{model}', pretrained=True)\"), "
                f"or set the spec option '{spec_option_path('weights')}' to a local checkpoint file, or to null."
            ) from None
    else:
        try:
            net = build()
        except Exception as err:
            raise ValueError(f"{weights}: cannot load it as timm {model} weights: {err}") from err
    if not features:
        make_timm_vit_dynamic(net)
    return net.eval()


@VISION_ENCODERS.register("timm")
class TimmVision(PyramidEncoder):
    """A timm backbone as a multi-scale encoder (see the module docstring). ``out_indices`` picks
    feature levels of hierarchical models; ``blocks`` and ``pyramid`` configure the ViT adapter."""

    def __init__(
        self,
        *,
        model: str,
        weights: str | None = "pretrained",
        frozen: bool = True,
        precision: Literal["fp32", "fp16", "bf16"] = "fp32",
        bn_stats: Literal["frozen", "update"] = "frozen",
        out_indices: list[int] | None = None,
        blocks: list[int] | None = None,
        pyramid: Literal["deconv", "interpolate"] = "deconv",
    ):
        super().__init__()
        self.model_name = model
        self.weights = weights
        plan = timm_plan(model)
        self.kind = plan["kind"]
        features = self.kind == "cnn"
        indices = tuple(out_indices) if out_indices is not None else None
        family = f"timm:{model}" + (f":{indices}" if features and indices is not None else "")
        source = ("name", "pretrained") if weights == "pretrained" else source_id(weights)
        net = self._setup(family=family, source=source,
                          build=lambda: load_timm(model, weights, features=features, out_indices=indices, seeded=True),
                          frozen=frozen, precision=precision, bn_stats=bn_stats)
        self.pyramid = None
        if features:
            self.out_channels = [int(c) for c in net.feature_info.channels()]
            self.strides = [int(r) for r in net.feature_info.reduction()]
        else:
            self.patch = tuple(plan["patch"])
            try:
                self.blocks = check_blocks(blocks, plan["depth"])
            except ValueError as err:
                raise SpecError(spec_option_path("blocks"), str(err)) from None
            self.pyramid = SimpleFeaturePyramid(plan["dim"], pyramid)
            self.out_channels = list(self.pyramid.out_channels)
            self.strides = list(self.pyramid.strides)
        cfg = getattr(net, "pretrained_cfg", None) or {}
        self.mean = tuple(float(v) for v in cfg.get("mean", (0.485, 0.456, 0.406)))
        self.std = tuple(float(v) for v in cfg.get("std", (0.229, 0.224, 0.225)))

    @classmethod
    def validate_spec(cls, resolved: dict, path: str) -> None:
        import timm

        model = resolved["model"]
        if not _known(model):
            check_model_name(model, timm.list_models(), "timm", path, " (see timm.list_models())")
        weights = resolved.get("weights")
        if weights not in (None, "pretrained") and not os.path.isfile(weights):
            raise SpecError(join_path(path, "weights"),
                            f"{weights!r} is neither 'pretrained' (timm's pretrained weights of the model) nor an "
                            f"existing file; null gives random weights")
        plan = timm_plan(model)
        if plan["kind"] == "cnn" and resolved.get("out_indices") is not None:
            n = len(plan["strides"])
            bad = [i for i in resolved["out_indices"] if not -n <= i < n]
            if bad:
                raise SpecError(join_path(path, "out_indices"), f"{bad} out of range: {model} has {n} feature levels")

    @classmethod
    def spec_strides(cls, resolved: dict) -> list[int]:
        plan = timm_plan(resolved["model"])
        if plan["kind"] == "vit":
            return [4, 8, 16, 32]
        strides = list(plan["strides"])
        if resolved.get("out_indices") is not None:
            strides = [strides[i] for i in resolved["out_indices"]]
        return strides

    def _features(self, net: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
        if self.pyramid is None:
            return list(net(x))
        return timm_vit_tokens(net, vit_input(x, self.patch), self.blocks)

    def _adapt(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        if self.pyramid is None:
            return feats
        return [f.float() for f in self.pyramid(feats)]

    def extra_repr(self) -> str:
        return f"model={self.model_name!r}, weights={self.weights!r}, frozen={self.frozen}, kind={self.kind!r}"
