"""Any Hugging Face text encoder (``hf_text``): ``transformers.AutoModel`` + ``AutoTokenizer``.

``model`` is a hub name (``bert-base-uncased``, ``roberta-base``, ``distilbert-base-uncased``,
``google-t5/t5-small``, ``google/siglip-base-patch16-224``, ``openai/clip-vit-base-patch32``) or a
local directory written by ``save_pretrained``. Of composite models only the text part runs: the
encoder of encoder-decoder models (T5), the ``text_model`` of two-tower models (CLIP, SigLIP).

``weights``: ``pretrained`` (the weights of ``model``), a local directory, or ``None`` (random
init from ``model``'s config; ``config`` overrides its fields, and a ``config`` with a
``model_type`` builds the architecture from transformers' defaults for that type with no file at
all). ``pooling`` makes the sentence vector: ``cls`` (first token), ``mean`` (over real tokens) or
``eos`` (last real token, for causal/CLIP-style towers); ``projection`` adds a trainable
``Linear(hidden, projection)``. The tokenizer (``tokenizer``, default ``model``; a hub name, a
directory or a ``vocab.txt`` file) is loaded on first use, so counting parameters needs none.
"""
from __future__ import annotations

import json
import os
from typing import Annotated, Literal

import torch
from torch import nn

from cliport.registry import TEXT_ENCODERS, Range, SpecError, join_path

from .backbone import report_once
from .hf_tokens import TransformersText
from .shared import (
    OncePerProcess,
    hub_download_failed,
    FrozenHolder,
    LRUCache,
    Ref,
    WeightsNotFoundError,
    seeded_init,
    shared_model,
    source_id,
)

__all__ = ["HFText", "load_hf_text", "load_hf_tokenizer"]

_tokenizers = OncePerProcess()


def _transformers():
    try:
        import transformers
    except ImportError as err:
        raise ImportError("the hf_text encoder needs the 'transformers' package: pip install cliport[bert]") from err
    return transformers


def _offline_error(what: str, name: str, option: str, err: Exception, example: str) -> WeightsNotFoundError:
    return hub_download_failed(
        f"Hugging Face {what} {name!r}", "transformers", err, f"import transformers; {example}('{name}')", option,
        "a local directory written by save_pretrained"
        + ("; or give 'config' with a 'model_type' to build a random architecture with no file." if what == "config"
           else "."))


def load_hf_config(model: str, overrides: dict | None):
    tf = _transformers()
    overrides = dict(overrides or {})
    if "model_type" in overrides:
        kind = overrides.pop("model_type")
        return tf.AutoConfig.for_model(kind, **overrides)
    try:
        return tf.AutoConfig.from_pretrained(model, **overrides)
    except OSError as err:
        raise _offline_error("config", model, "model", err, "transformers.AutoConfig.from_pretrained") from None


def text_part(model: nn.Module) -> nn.Module:
    """The text encoder inside a transformers model (itself for plain encoders)."""
    if getattr(model.config, "is_encoder_decoder", False) and hasattr(model, "get_encoder"):
        return model.get_encoder()
    inner = getattr(model, "text_model", None)
    if isinstance(inner, nn.Module) and hasattr(model, "vision_model"):
        return inner
    return model


def load_hf_text(model: str, weights: str | None, config: dict | None, *, seeded: bool = False,
                 option: str | None = None) -> nn.Module:
    """The text part of a transformers model, CPU, float32, eval. ``option`` is the spec option a
    download error names (default: ``weights`` for a local directory, else ``model``)."""
    tf = _transformers()
    if weights is None:
        cfg = load_hf_config(model, config)
        report_once(("hf_text", model), f"transformers {model}: random initialisation (weights: null)")
        build = lambda: tf.AutoModel.from_config(cfg)  # noqa: E731
        net = seeded_init(build) if seeded else build()
        return text_part(net).float().eval()
    source = model if weights == "pretrained" else weights
    extra = dict(config or {})
    extra.pop("model_type", None)
    try:
        net = tf.AutoModel.from_pretrained(source, **extra)
    except OSError as err:
        if os.path.isdir(source):
            raise ValueError(f"{source}: cannot load a transformers model from this directory: {err}") from err
        raise _offline_error("model", source, option or ("weights" if weights != "pretrained" else "model"), err,
                             "transformers.AutoModel.from_pretrained") from None
    return text_part(net).float().eval()


def _has_vocabulary(tok) -> bool:
    return len(tok.get_vocab()) > len(set(tok.all_special_tokens))


def load_hf_tokenizer(source: str, tokenizer_class: str = "AutoTokenizer"):
    """A tokenizer from a hub name, a local directory or a ``vocab.txt`` file (one per source per
    process), built by transformers' ``tokenizer_class``. A tokenizer without a vocabulary
    (transformers builds an empty one when it finds no vocabulary file) is refused."""
    tf = _transformers()
    cls = getattr(tf, tokenizer_class)

    def build():
        if os.path.isfile(source):
            tok = (tf.BertTokenizer if tokenizer_class == "AutoTokenizer" else cls)(source, do_lower_case=True)
            if not _has_vocabulary(tok):
                raise ValueError(f"{source}: no vocabulary in this file (expected one token per line)")
            return tok
        try:
            tok = cls.from_pretrained(source)
            if not _has_vocabulary(tok):
                raise OSError("no vocabulary file found")
        except (OSError, ValueError) as err:
            if os.path.isdir(source):
                raise ValueError(f"{source}: cannot load a tokenizer with a vocabulary from this directory: {err}") from err
            raise _offline_error("tokenizer", source, "tokenizer", err,
                                 f"transformers.{tokenizer_class}.from_pretrained") from None
        return tok

    return _tokenizers.get((tokenizer_class, source_id(source)), build)


def _validate(resolved: dict, path: str) -> None:
    weights = resolved.get("weights")
    if weights not in (None, "pretrained") and not os.path.isdir(weights):
        raise SpecError(join_path(path, "weights"),
                        f"{weights!r} is neither 'pretrained' (the weights of 'model') nor a local directory; "
                        f"null gives random weights")
    config = resolved.get("config")
    if config is not None:
        try:
            json.dumps(config)
        except TypeError:
            raise SpecError(join_path(path, "config"), "must be plain data (numbers, strings, lists, mappings)") from None


def _hidden_size(config) -> int:
    for name in ("hidden_size", "d_model", "dim", "n_embd"):
        value = getattr(config, name, None)
        if isinstance(value, int):
            return value
    raise ValueError(f"cannot tell the hidden size of a {type(config).__name__}")


@TEXT_ENCODERS.register("hf_text")
class HFText(TransformersText, FrozenHolder):
    """A transformers text encoder: ``sentence [B, dim]`` (pooled, optionally projected),
    ``tokens [B, T, hidden]``, ``mask [B, T]`` (true on real tokens). Frozen: the pooled and token
    features of each distinct string are computed once per device and shared."""

    validate_spec = staticmethod(_validate)
    #: the attribute of the model when it is trained (its parameters' prefix in a state dict)
    net_name = "net"
    #: the spec option a download error of the model names
    model_option: str | None = None
    #: transformers' tokenizer class
    tokenizer_class = "AutoTokenizer"

    def __init__(
        self,
        *,
        model: str,
        weights: str | None = "pretrained",
        tokenizer: str | None = None,
        config: dict | None = None,
        pooling: Literal["cls", "mean", "eos"] = "mean",
        projection: Annotated[int | None, Range(min=1)] = None,
        frozen: bool = True,
        max_length: int | None = None,
    ):
        super().__init__()
        self.model_name = model
        self.weights = weights
        self.frozen = frozen
        self.pooling = pooling
        self.tokenizer_source = tokenizer or model
        family = f"transformers:{model}:{json.dumps(config, sort_keys=True) if config else ''}"
        source = ("name", "pretrained") if weights == "pretrained" else source_id(weights)
        if frozen:
            self._hold(shared_model(family, source, lambda: load_hf_text(model, weights, config, seeded=True,
                                                                         option=self.model_option), device="cpu"))
            net = self.shared
        else:
            self._hold(None)
            net = load_hf_text(model, weights, config, option=self.model_option)
            setattr(self, self.net_name, net)
        self.token_dim = _hidden_size(net.config)
        self.vocab_size = getattr(net.config, "vocab_size", None)
        self.max_length = max_length or getattr(net.config, "max_position_embeddings", None)
        self.projection = nn.Linear(self.token_dim, projection) if projection else None
        self.dim = projection or self.token_dim
        self._tokenizer_ref = Ref(None)
        self._ids = LRUCache()

    @property
    def tokenizer(self):
        if self._tokenizer_ref.value is None:
            self._tokenizer_ref.value = load_hf_tokenizer(self.tokenizer_source, self.tokenizer_class)
        return self._tokenizer_ref.value

    @property
    def device(self) -> torch.device:
        if self.frozen:
            return self.shared_entry.device
        return next(self._trainable_net().parameters()).device

    @property
    def model_label(self) -> str:
        return self.model_name

    def _trainable_net(self) -> nn.Module:
        return getattr(self, self.net_name)

    def _features_key(self) -> str:
        return f"hf_text:{self.pooling}:{source_id(self.tokenizer_source)}"

    def extra_repr(self) -> str:
        return (f"model={self.model_name!r}, weights={self.weights!r}, pooling={self.pooling!r}, "
                f"frozen={self.frozen}")
