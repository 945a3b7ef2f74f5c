"""CLIP RN50 (open_clip ``RN50-quickgelu``): the vision trunk before the attention pool and the
text transformer with per-token features.

``weights`` is an open_clip pretrained tag (``openai`` by default, loaded through open_clip's
own Hugging Face hub cache), a local file (a state dict in ``.safetensors``, or ``.pt``/``.pth``/
``.bin`` read with ``torch.load(weights_only=True)``, or OpenAI's TorchScript ``RN50.pt``), or
``None`` for random initialisation. ``clip_rn50`` and ``clip_text`` naming the same weights and
precision share one frozen open_clip model.
"""
from __future__ import annotations

import os
import warnings
import zipfile
from functools import lru_cache
from typing import Literal

import torch
from torch import nn

from cliport.registry import TEXT_ENCODERS, VISION_ENCODERS, SpecError, join_path

from .backbone import check_rgb
from .clip_tokens import ClipStyleText
from .shared import (
    hub_download_failed,
    PRECISION_DTYPES,
    FrozenHolder,
    LRUCache,
    Ref,
    SharedModel,
    cached_rows,
    check_texts,
    seeded_init,
    shared_model,
    source_id,
    spec_option_path,
)

__all__ = ["ClipRN50", "ClipText", "CLIP_MODEL_NAME", "CLIP_MEAN", "CLIP_STD", "load_clip", "clip_tags"]

CLIP_MODEL_NAME = "RN50-quickgelu"
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
_FAMILY = f"open_clip:{CLIP_MODEL_NAME}"
# open_clip's tags for RN50-quickgelu, to validate specs without importing open_clip.
_KNOWN_TAGS = ("openai", "yfcc15m", "cc12m")
# Entries of OpenAI's checkpoints that are not tensors of the model.
_OPENAI_EXTRA_KEYS = ("input_resolution", "context_length", "vocab_size", "attn_mask")


def clip_tags() -> list[str]:
    """open_clip's pretrained tags for RN50-quickgelu (``openai``, ``yfcc15m``, ``cc12m``)."""
    import open_clip

    return list(open_clip.list_pretrained_tags_by_model(CLIP_MODEL_NAME))


def _is_torchscript(path: str) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
    return any(n.endswith("/constants.pkl") or "/code/" in n for n in names)


def _create(pretrained: str | None) -> nn.Module:
    import open_clip

    from .backbone import quiet_logger, report_once

    if pretrained is None:
        report_once(("open_clip", CLIP_MODEL_NAME), f"open_clip {CLIP_MODEL_NAME}: random initialisation")
    # open_clip logs a warning for every random init ("Model initialized randomly"); say it once instead
    with quiet_logger("open_clip"):
        return open_clip.create_model(CLIP_MODEL_NAME, pretrained=pretrained, device="cpu", precision="fp32")


def _load_torchscript(path: str) -> nn.Module:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # torch.jit.load is deprecated in favour of export
        archive = torch.jit.load(path, map_location="cpu")
    state = {k: v.float() if v.is_floating_point() else v for k, v in archive.state_dict().items()
             if k not in _OPENAI_EXTRA_KEYS}
    model = _create(None)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(f"{path}: TorchScript archive is not a CLIP {CLIP_MODEL_NAME} checkpoint: {err}") from None
    return model


def load_clip(weights: str | None, *, seeded: bool = False) -> nn.Module:
    """An open_clip ``RN50-quickgelu`` model on the CPU in float32 (eval mode).

    ``weights``: a pretrained tag, a local checkpoint file, or None (random init; under the fixed
    seed when ``seeded``). Raises :class:`WeightsNotFoundError` when a tag's file is neither
    cached nor downloadable.
    """
    if weights is None:
        model = seeded_init(lambda: _create(None)) if seeded else _create(None)
    elif os.path.isfile(weights):
        if _is_torchscript(weights):
            model = _load_torchscript(weights)
        else:
            try:
                model = _create(weights)
            except Exception as err:
                raise ValueError(f"{weights}: cannot load it as a CLIP {CLIP_MODEL_NAME} state dict: {err}") from err
    elif weights in clip_tags():
        try:
            model = _create(weights)
        except (RuntimeError, OSError) as err:
            raise hub_download_failed(
                f"CLIP {CLIP_MODEL_NAME} weights {weights!r}", "open_clip", err,
                f"import open_clip; open_clip.create_model('{CLIP_MODEL_NAME}', pretrained='{weights}')", "weights",
                "a local file: a CLIP state dict (.safetensors, .pt, .bin) or OpenAI's TorchScript RN50.pt.") from None
    else:
        raise FileNotFoundError(
            f"{spec_option_path('weights')}: {weights!r} is neither an open_clip pretrained tag for "
            f"{CLIP_MODEL_NAME} ({', '.join(clip_tags())}) nor an existing file"
        )
    return model.eval()


def clip_convert(model: nn.Module, dtype: torch.dtype) -> None:
    """Cast like open_clip's (and the original's) half precision: convolution, linear and
    attention weights in ``dtype``, normalisation layers kept in float32."""
    import open_clip

    if dtype == torch.float32:
        model.float()
    else:
        open_clip.convert_weights_to_lp(model, dtype=dtype)


def _validate_weights(resolved: dict, path: str) -> None:
    weights = resolved.get("weights")
    if weights is None or weights in _KNOWN_TAGS or os.path.isfile(weights) or weights in clip_tags():
        return
    raise SpecError(
        join_path(path, "weights"),
        f"{weights!r} is neither an open_clip pretrained tag for {CLIP_MODEL_NAME} "
        f"({', '.join(clip_tags())}) nor an existing file",
    )


def _shared_clip(weights: str | None, precision: str) -> SharedModel:
    return shared_model(
        _FAMILY,
        source_id(weights, clip_tags()),
        lambda: load_clip(weights, seeded=True),
        clip_convert,
        precision=precision,
        device="cpu",
    )


def _trainable_clip(weights: str | None, precision: str) -> nn.Module:
    model = load_clip(weights)
    dtype = PRECISION_DTYPES[precision]
    if dtype != torch.float32:
        clip_convert(model, dtype)
    return model


def _clip_trunk(visual: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
    x = visual.stem(x)
    feats = [x]
    for layer in (visual.layer1, visual.layer2, visual.layer3, visual.layer4):
        x = layer(x)
        feats.append(x)
    return feats


@VISION_ENCODERS.register("clip_rn50")
class ClipRN50(FrozenHolder):
    """CLIP's modified ResNet50 up to layer4 (the attention pool is never run).

    ``forward(rgb)`` takes RGB normalised with :attr:`mean`/:attr:`std`, ``[N, 3, H, W]``, and
    returns float32 ``[stem (after its avgpool), layer1, layer2, layer3, layer4]`` at strides
    4, 4, 8, 16, 32 with :attr:`out_channels` ``[64, 256, 512, 1024, 2048]``.

    ``bn_stats: update`` reproduces the original code, where a frozen CLIP's BatchNorm layers
    followed the stream's train mode and updated their running statistics (no gradients); it
    needs a private, checkpointed copy instead of the shared one.
    """

    mean = CLIP_MEAN
    std = CLIP_STD
    validate_spec = staticmethod(_validate_weights)

    def __init__(
        self,
        *,
        weights: str | None = "openai",
        frozen: bool = True,
        precision: Literal["fp32", "fp16", "bf16"] = "fp32",
        bn_stats: Literal["frozen", "update"] = "frozen",
    ):
        super().__init__()
        self.weights = weights
        self.frozen = frozen
        self.precision = precision
        self.bn_stats = bn_stats
        if frozen and bn_stats == "frozen":
            self._hold(_shared_clip(weights, precision))
            visual = self.shared.visual
        else:
            # Trainable, or frozen with the original's BatchNorm behaviour: a private copy whose
            # BatchNorm layers follow .train()/.eval() (and whose statistics are checkpointed).
            self._hold(None)
            self.visual = _trainable_clip(weights, precision).visual
            if frozen:
                self.visual.requires_grad_(False)
            visual = self.visual
        self.out_channels = [visual.bn3.num_features] + [layer[-1].bn3.num_features for layer in
                                                          (visual.layer1, visual.layer2, visual.layer3, visual.layer4)]
        self.strides = [4, 4, 8, 16, 32]

    @property
    def backbone(self) -> nn.Module:
        """The open_clip ``ModifiedResNet`` in use (the shared one when frozen)."""
        return self.shared.visual if self.shared_entry is not None else self.visual

    def forward(self, rgb: torch.Tensor) -> list[torch.Tensor]:
        check_rgb(rgb, type(self).__name__)
        visual = self.backbone
        x = rgb.to(visual.conv1.weight.dtype)
        if self.frozen:
            with torch.no_grad():
                feats = _clip_trunk(visual, x)
        else:
            feats = _clip_trunk(visual, x)
        return [f.float() for f in feats]

    def extra_repr(self) -> str:
        return (f"weights={self.weights!r}, frozen={self.frozen}, precision={self.precision!r}, "
                f"bn_stats={self.bn_stats!r}")


class _ClipTextTower(nn.Module):
    """The text half of an open_clip CLIP model, for a trainable (``frozen: false``) clip_text."""

    def __init__(self, clip: nn.Module):
        super().__init__()
        self.token_embedding = clip.token_embedding
        self.positional_embedding = clip.positional_embedding
        self.transformer = clip.transformer
        self.ln_final = clip.ln_final
        self.text_projection = clip.text_projection
        self.register_buffer("attn_mask", clip.attn_mask, persistent=False)


def _encode_clip_tokens(text: nn.Module, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(sentence [B, 1024], tokens [B, T, 512]) as in open_clip's ``encode_text``: token and
    position embeddings, causal transformer, ln_final; the sentence is the EOT token's feature
    times ``text_projection``."""
    cast = text.transformer.get_cast_dtype()
    x = text.token_embedding(ids).to(cast)
    x = x + text.positional_embedding.to(cast)
    x = text.transformer(x, attn_mask=text.attn_mask)
    x = text.ln_final(x)
    eot = x[torch.arange(x.shape[0], device=x.device), ids.argmax(dim=-1)]
    projection = text.text_projection
    sentence = projection(eot) if isinstance(projection, nn.Linear) else eot @ projection
    return sentence.float(), x.float()


@lru_cache(maxsize=1)
def _tokenizer():
    import open_clip

    return open_clip.get_tokenizer(CLIP_MODEL_NAME)


@TEXT_ENCODERS.register("clip_text")
class ClipText(ClipStyleText, FrozenHolder):
    """CLIP's text transformer (BPE tokenizer bundled with open_clip; context 77).

    ``encode(texts)`` returns ``sentence [B, 1024]`` (EOT feature x text_projection),
    ``tokens [B, 77, 512]`` (after ln_final) and ``mask [B, 77]`` (token id != 0, so SOT and EOT
    count). Frozen: each distinct string is encoded once per device (shared with every
    clip_text on the same weights).
    """

    validate_spec = staticmethod(_validate_weights)

    def __init__(
        self,
        *,
        weights: str | None = "openai",
        frozen: bool = True,
        precision: Literal["fp32", "fp16", "bf16"] = "fp32",
    ):
        super().__init__()
        self.weights = weights
        self.frozen = frozen
        self.precision = precision
        self._tokenizer_ref = Ref(_tokenizer())
        if frozen:
            self._hold(_shared_clip(weights, precision))
            text = self.shared
        else:
            self._hold(None)
            self.text = _ClipTextTower(_trainable_clip(weights, precision))
            text = self.text
        projection = text.text_projection
        self.dim = projection.out_features if isinstance(projection, nn.Linear) else projection.shape[1]
        self.token_dim = text.ln_final.weight.shape[0]
        self.context_length = text.positional_embedding.shape[0]
        self._ids = LRUCache()

    @property
    def tokenizer(self):
        """open_clip's SimpleTokenizer (shared, not copied with the module)."""
        return self._tokenizer_ref.value

    @property
    def device(self) -> torch.device:
        if self.frozen:
            return self.shared_entry.device
        return self.text.positional_embedding.device

    def tokenize(self, texts: list[str]) -> torch.Tensor:
        """Token ids ``[B, context_length]`` (long, CPU), SOT ... EOT then zeros."""
        texts = check_texts(texts, type(self).__name__)
        rows = cached_rows(self._ids, texts, self._tokenize_uncached)
        if not rows:
            return torch.zeros(0, self.context_length, dtype=torch.long)
        return torch.stack([r[0] for r in rows])

    def _tokenize_uncached(self, texts: list[str]) -> list[tuple]:
        tok = self.tokenizer
        rows = []
        for text in texts:
            body = tok.encode(text)
            n = len(body) + 2
            if n > self.context_length:
                raise ValueError(
                    f"instruction is {n} tokens long (with start and end), longer than CLIP's context of "
                    f"{self.context_length}: {text!r}"
                )
            ids = torch.zeros(self.context_length, dtype=torch.long)
            ids[:n] = torch.tensor([tok.sot_token_id, *body, tok.eot_token_id], dtype=torch.long)
            rows.append((ids,))
        return rows

    pad_id = 0  # CLIP pads with zeros after EOT

    @staticmethod
    def _text_features(net: nn.Module, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return _encode_clip_tokens(net, ids)

    def _trainable_net(self) -> nn.Module:
        return self.text

    def _features_key(self) -> str:
        return "clip_text"

    def extra_repr(self) -> str:
        return f"weights={self.weights!r}, frozen={self.frozen}, precision={self.precision!r}"
