"""Any open_clip model as a vision encoder (``open_clip``) or a text encoder (``open_clip_text``).

``model`` is any name ``open_clip.list_models()`` knows: ResNet CLIPs (``RN50-quickgelu``, ``RN101``,
``RN50x4`` ... ``RN50x64``), ConvNeXt CLIPs (``convnext_base_w``), ViT CLIPs and SigLIP / SigLIP 2
(``ViT-B-16``, ``ViT-B-16-SigLIP2``). ``weights`` is one of that model's pretrained tags (loaded
through open_clip's own Hugging Face hub cache), a local checkpoint file, or ``None`` for random
initialisation. Vision and text encoders naming the same model, weights and precision share one
frozen open_clip model per process.

Vision features: ResNets give ``[stem, layer1..layer4]`` (strides 4, 4, 8, 16, 32, exactly what
``clip_rn50`` computes); timm-backed CNNs (ConvNeXt) give their stages through
``forward_intermediates`` (strides 4, 8, 16, 32); ViTs give the chosen blocks' patch tokens
turned into a pyramid at strides 4, 8, 16, 32 (:mod:`cliport.encoders.vit`). ``mean``/``std``
come from the model's open_clip preprocess config.
"""
from __future__ import annotations

import os
from functools import lru_cache
from typing import Literal

import torch
from torch import nn

from cliport.registry import TEXT_ENCODERS, VISION_ENCODERS, SpecError, join_path

from .backbone import PyramidEncoder, check_model_name, meta_build, quiet_logger, report_once
from .clip import CLIP_MODEL_NAME, clip_convert, load_clip
from .clip_tokens import ClipStyleText
from .shared import (
    OncePerProcess,
    hub_download_failed,
    hf_cache_dir,
    FrozenHolder,
    LRUCache,
    Ref,
    WeightsNotFoundError,
    cached_rows,
    check_texts,
    seeded_init,
    shared_model,
    source_id,
    spec_option_path,
)
from .vit import (
    PYRAMID_STRIDES,
    SimpleFeaturePyramid,
    check_blocks,
    make_timm_vit_dynamic,
    openclip_vit_tokens,
    timm_vit_tokens,
    vit_input,
)

__all__ = ["OpenClipVision", "OpenClipText", "load_open_clip", "open_clip_tags"]


def open_clip_tags(model: str) -> list[str]:
    import open_clip

    return list(open_clip.list_pretrained_tags_by_model(model))


def _create(model: str, pretrained: str | None) -> nn.Module:
    import open_clip

    with quiet_logger("open_clip"):
        return open_clip.create_model(model, pretrained=pretrained, device="cpu", precision="fp32")


def load_open_clip(model: str, weights: str | None, *, seeded: bool = False) -> nn.Module:
    """An open_clip model on the CPU in float32 (eval mode). ``RN50-quickgelu`` goes through
    :func:`cliport.encoders.clip.load_clip` (which also reads OpenAI's TorchScript archive)."""
    if model == CLIP_MODEL_NAME:
        return load_clip(weights, seeded=seeded)
    if weights is None:
        report_once(("open_clip", model), f"open_clip {model}: random initialisation (weights: null)")
        net = seeded_init(lambda: _create(model, None)) if seeded else _create(model, None)
    elif os.path.isfile(weights):
        try:
            net = _create(model, weights)
        except Exception as err:
            raise ValueError(f"{weights}: cannot load it as an open_clip {model} checkpoint: {err}") from err
    elif weights in open_clip_tags(model):
        try:
            net = _create(model, weights)
        except (RuntimeError, OSError) as err:
            raise hub_download_failed(
                f"open_clip {model} weights {weights!r}", "open_clip", err,
                f"import open_clip; open_clip.create_model('{model}', pretrained='{weights}')", "weights",
                "a local checkpoint file, or to null for random initialisation.") from None
    else:
        raise FileNotFoundError(
            f"{spec_option_path('weights')}: {weights!r} is neither an open_clip pretrained tag for {model} "
            f"({', '.join(open_clip_tags(model)) or 'none'}) nor an existing file"
        )
    return net.eval()


def _shared_key(model: str, weights: str | None) -> tuple[str, tuple]:
    return f"open_clip:{model}", source_id(weights, open_clip_tags(model))


def _validate_model_and_weights(resolved: dict, path: str) -> None:
    import open_clip

    model = resolved["model"]
    if model.startswith(("hf-hub:", "local-dir:")):
        return
    check_model_name(model, open_clip.list_models(), "open_clip", path, " (see open_clip.list_models())")
    weights = resolved.get("weights")
    if weights is None or os.path.isfile(weights) or weights in open_clip_tags(model):
        return
    raise SpecError(join_path(path, "weights"),
                    f"{weights!r} is neither an open_clip pretrained tag for {model} "
                    f"({', '.join(open_clip_tags(model)) or 'none'}) nor an existing file; null gives random weights")


# -- vision ---------------------------------------------------------------------------------------


def _timm_is_vit(trunk: nn.Module) -> bool:
    info = getattr(trunk, "feature_info", None) or []
    reductions = {f["reduction"] for f in info}
    return hasattr(trunk, "patch_embed") and hasattr(trunk, "blocks") and len(reductions) <= 1


def _kind(visual: nn.Module) -> str:
    if hasattr(visual, "stem") and hasattr(visual, "layer4"):
        return "resnet"
    if hasattr(visual, "trunk"):
        return "timm_vit" if _timm_is_vit(visual.trunk) else "timm_cnn"
    if hasattr(visual, "conv1") and hasattr(visual, "transformer"):
        return "vit"
    raise ValueError(f"open_clip vision tower {type(visual).__name__} is not supported (not a ResNet, timm or ViT tower)")


@lru_cache(maxsize=64)
def _config_kind(model: str) -> tuple[str, tuple[int, ...]]:
    """(kind, strides) of an open_clip model from its config, without building it."""
    import open_clip

    cfg = (open_clip.get_model_config(model) or {}).get("vision_cfg", {})
    if isinstance(cfg.get("layers"), (list, tuple)):
        return "resnet", (4, 4, 8, 16, 32)
    name = cfg.get("timm_model_name")
    if name:
        import timm

        trunk = meta_build(lambda: timm.create_model(name, pretrained=False))
        if _timm_is_vit(trunk):
            return "timm_vit", tuple(PYRAMID_STRIDES)
        return "timm_cnn", tuple(f["reduction"] for f in trunk.feature_info)
    return "vit", tuple(PYRAMID_STRIDES)


def _resnet_trunk(visual: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
    x = visual.stem(x)
    feats = [x]
    for layer in (visual.layer1, visual.layer2, visual.layer3, visual.layer4):
        x = layer(x)
        feats.append(x)
    return feats


def _visual(model: nn.Module) -> nn.Module:
    visual = model.visual
    if _kind(visual) == "timm_vit":
        make_timm_vit_dynamic(visual.trunk)
    return visual


@VISION_ENCODERS.register("open_clip")
class OpenClipVision(PyramidEncoder):
    """The vision tower of any open_clip model as a multi-scale encoder (see the module docstring).

    ``blocks`` (ViTs only): the block indices whose tokens make the pyramid's levels at strides
    4, 8, 16, 32 (four indices, or one for all levels; default: the last block of each quarter).
    ``pyramid`` (ViTs only): ``deconv`` (trainable transposed convolutions, ViTDet's simple
    feature pyramid) or ``interpolate`` (no parameters). ``bn_stats: update``: a private frozen
    copy whose BatchNorm layers follow ``.train()`` (ResNets; see ``clip_rn50``).
    """

    _private = "visual"

    def __init__(
        self,
        *,
        model: str = CLIP_MODEL_NAME,
        weights: str | None = "openai",
        frozen: bool = True,
        precision: Literal["fp32", "fp16", "bf16"] = "fp32",
        bn_stats: Literal["frozen", "update"] = "frozen",
        blocks: list[int] | None = None,
        pyramid: Literal["deconv", "interpolate"] = "deconv",
    ):
        super().__init__()
        self.model_name = model
        self.weights = weights
        family, source = _shared_key(model, weights)
        visual = self._setup(family=family, source=source, build=lambda: load_open_clip(model, weights, seeded=True),
                             convert=clip_convert, frozen=frozen, precision=precision, bn_stats=bn_stats,
                             select=_visual)
        self.kind = _kind(visual)
        self.pyramid = None
        if self.kind == "resnet":
            self.out_channels = [visual.bn3.num_features] + [layer[-1].bn3.num_features for layer in
                                                              (visual.layer1, visual.layer2, visual.layer3, visual.layer4)]
            self.strides = [4, 4, 8, 16, 32]
        elif self.kind == "timm_cnn":
            info = visual.trunk.feature_info
            self.out_channels = [int(f["num_chs"]) for f in info]
            self.strides = [int(f["reduction"]) for f in info]
        else:
            if self.kind == "vit":
                depth, dim = len(visual.transformer.resblocks), visual.transformer.width
                self.patch = tuple(visual.patch_size)
            else:
                trunk = visual.trunk
                depth, dim = len(trunk.blocks), trunk.embed_dim
                self.patch = tuple(trunk.patch_embed.patch_size)
            try:
                self.blocks = check_blocks(blocks, depth)
            except ValueError as err:
                raise SpecError(spec_option_path("blocks"), str(err)) from None
            self.pyramid = SimpleFeaturePyramid(dim, pyramid)
            self.out_channels = list(self.pyramid.out_channels)
            self.strides = list(self.pyramid.strides)
        import open_clip

        cfg = open_clip.get_model_preprocess_cfg(self._holder_model())
        self.mean = tuple(float(v) for v in cfg.get("mean", (0.48145466, 0.4578275, 0.40821073)))
        self.std = tuple(float(v) for v in cfg.get("std", (0.26862954, 0.26130258, 0.27577711)))

    def _holder_model(self) -> nn.Module:
        if self.shared_entry is not None:
            return self.shared_entry.model
        return self.visual

    @classmethod
    def validate_spec(cls, resolved: dict, path: str) -> None:
        _validate_model_and_weights(resolved, path)

    @classmethod
    def spec_strides(cls, resolved: dict) -> list[int] | None:
        """The strides of the maps this encoder returns, from the spec alone (no weights)."""
        if resolved["model"].startswith(("hf-hub:", "local-dir:")):
            return None
        return list(_config_kind(resolved["model"])[1])

    def _features(self, visual: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
        if self.kind == "resnet":
            return _resnet_trunk(visual, x)
        if self.kind == "timm_cnn":
            return visual.trunk.forward_intermediates(x, intermediates_only=True)
        x = vit_input(x, self.patch)
        if self.kind == "vit":
            return openclip_vit_tokens(visual, x, self.blocks)
        return timm_vit_tokens(visual.trunk, x, self.blocks)

    def _adapt(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        if self.pyramid is None:
            return feats
        return [f.float() for f in self.pyramid(feats)]

    def extra_repr(self) -> str:
        return (f"model={self.model_name!r}, weights={self.weights!r}, frozen={self.frozen}, "
                f"precision={self.precision!r}, kind={self.kind!r}")


# -- text -------------------------------------------------------------------------------------


def _text_features(model: nn.Module, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(sentence [B, D], tokens [B, T, W]) of an open_clip model's text tower, as ``encode_text``
    computes the sentence (pooling and projection of the model's own config)."""
    tower = getattr(model, "text", None)
    if tower is not None:  # CustomTextCLIP (SigLIP, ...): the tower returns tokens when asked
        before = getattr(tower, "output_tokens", False)
        tower.output_tokens = True  # for this call only: encode_text of the shared model stays as it was
        try:
            pooled, tokens = tower(ids)
        finally:
            tower.output_tokens = before
        return pooled.float(), tokens.float()
    from open_clip.transformer import text_global_pool

    cast = model.transformer.get_cast_dtype()
    x = model.token_embedding(ids).to(cast)
    x = x + model.positional_embedding.to(cast)
    x = model.transformer(x, attn_mask=model.attn_mask)
    x = model.ln_final(x)
    pooled = text_global_pool(x, ids, model.text_pool_type, eos_token_id=getattr(model, "text_eos_id", None))
    projection = model.text_projection
    if projection is not None:
        pooled = projection(pooled) if isinstance(projection, nn.Linear) else pooled @ projection
    return pooled.float(), x.float()


class _TextOnly(nn.Module):
    """An open_clip model without its vision tower (a trainable text encoder's private copy)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        model.visual = None
        self.model = model


_tokenizers = OncePerProcess()


def open_clip_tokenizer(model: str):
    """open_clip's tokenizer for ``model`` (one per process); a clear error when it must be
    downloaded (SigLIP's Hugging Face tokenizers) and cannot be."""
    def build():
        import open_clip

        try:
            with quiet_logger("open_clip"):
                return open_clip.get_tokenizer(model)
        except (OSError, ValueError, RuntimeError) as err:
            raise WeightsNotFoundError(
                f"the tokenizer of open_clip {model} is not available: it comes from the Hugging Face hub "
                f"(cache {hf_cache_dir()}) and could not be loaded ({str(err).splitlines()[0]}). Download it once "
                f"with network access (python -c \"import open_clip; open_clip.get_tokenizer('{model}')\")."
            ) from None

    return _tokenizers.get(model, build)


@TEXT_ENCODERS.register("open_clip_text")
class OpenClipText(ClipStyleText, FrozenHolder):
    """The text tower of any open_clip model: ``sentence [B, D]`` (the model's own pooling and
    projection, what ``encode_text`` returns), ``tokens [B, T, W]`` (final layer, after its norm)
    and ``mask [B, T]`` (token id != the tokenizer's padding id). The tokenizer is open_clip's for
    the model, loaded on first use. Frozen: each distinct string is encoded once per device.
    """

    def __init__(
        self,
        *,
        model: str = CLIP_MODEL_NAME,
        weights: str | None = "openai",
        frozen: bool = True,
        precision: Literal["fp32", "fp16", "bf16"] = "fp32",
    ):
        super().__init__()
        self.model_name = model
        self.weights = weights
        self.frozen = frozen
        self.precision = precision
        family, source = _shared_key(model, weights)
        if frozen:
            self._hold(shared_model(family, source, lambda: load_open_clip(model, weights, seeded=True),
                                    clip_convert, precision=precision, device="cpu"))
            text = self.shared
        else:
            self._hold(None)
            net = load_open_clip(model, weights)
            if precision != "fp32":
                from .shared import PRECISION_DTYPES

                clip_convert(net, PRECISION_DTYPES[precision])
            self.text = _TextOnly(net)
            text = self.text.model
        import open_clip

        cfg = open_clip.get_model_config(model) or {}
        self.context_length = int(cfg.get("text_cfg", {}).get("context_length", 77))
        with torch.no_grad():
            sentence, tokens = _text_features(text, torch.zeros(1, self.context_length, dtype=torch.long))
        self.dim, self.token_dim = sentence.shape[-1], tokens.shape[-1]
        self._tokenizer_ref = Ref(None)
        self._ids = LRUCache()

    @classmethod
    def validate_spec(cls, resolved: dict, path: str) -> None:
        _validate_model_and_weights(resolved, path)

    @property
    def tokenizer(self):
        if self._tokenizer_ref.value is None:
            self._tokenizer_ref.value = open_clip_tokenizer(self.model_name)
        return self._tokenizer_ref.value

    @property
    def _model(self) -> nn.Module:
        return self.shared if self.frozen else self.text.model

    @property
    def device(self) -> torch.device:
        if self.frozen:
            return self.shared_entry.device
        return next(self.text.parameters()).device

    @property
    def pad_id(self) -> int:
        tok = self.tokenizer
        inner = getattr(tok, "tokenizer", None)
        pad = getattr(inner, "pad_token_id", None) if inner is not None else None
        return int(pad) if pad is not None else 0

    def _tokenize_uncached(self, texts: list[str]) -> list[tuple]:
        tok = self.tokenizer
        rows = []
        for text in texts:
            if hasattr(tok, "encode") and hasattr(tok, "sot_token_id"):
                n = len(tok.encode(text)) + 2
                if n > self.context_length:
                    raise ValueError(f"instruction is {n} tokens long (with start and end), longer than the "
                                     f"context of {self.context_length} of {self.model_name}: {text!r}")
            rows.append((tok([text], context_length=self.context_length)[0].long(),))
        return rows

    def tokenize(self, texts: list[str]) -> torch.Tensor:
        """Token ids ``[B, context_length]`` (long, CPU)."""
        texts = check_texts(texts, type(self).__name__)
        rows = cached_rows(self._ids, texts, self._tokenize_uncached)
        if not rows:
            return torch.zeros(0, self.context_length, dtype=torch.long)
        return torch.stack([r[0] for r in rows])

    @staticmethod
    def _text_features(net: nn.Module, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return _text_features(net, ids)

    def _trainable_net(self) -> nn.Module:
        return self.text.model

    def _features_key(self) -> str:
        return f"open_clip_text:{self.model_name}"

    def extra_repr(self) -> str:
        return f"model={self.model_name!r}, weights={self.weights!r}, frozen={self.frozen}, precision={self.precision!r}"
