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
import threading
from typing import Annotated, Literal

import torch
from torch import nn

from cliport.features import TextFeatures
from cliport.registry import TEXT_ENCODERS, Range, SpecError, join_path

from .backbone import report_once
from .clip import _hf_cache_dir
from .shared import (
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

__all__ = ["HFText", "load_hf_text", "load_hf_tokenizer"]

_lock = threading.Lock()
_tokenizers: dict[tuple, object] = {}


def _transformers():
    try:
        import transformers
    except ImportError as err:
        raise ImportError("the hf_text encoder needs the 'transformers' package: pip install cliport[bert]") from err
    return transformers


def _offline_error(what: str, name: str, option: str, err: Exception, example: str) -> WeightsNotFoundError:
    first = str(err).splitlines()[0] if str(err) else type(err).__name__
    return WeightsNotFoundError(
        f"Hugging Face {what} {name!r} is not available: transformers looks for it in the hub cache ({_hf_cache_dir()}) "
        f"and could not download it ({first}). Download it once with network access "
        f"(python -c \"import transformers; {example}('{name}')\"), or set the spec option "
        f"'{spec_option_path(option)}' to a local directory written by save_pretrained"
        + ("; or give 'config' with a 'model_type' to build a random architecture with no file." if what == "config"
           else ".")
    )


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


def load_hf_text(model: str, weights: str | None, config: dict | None, *, seeded: bool = False) -> nn.Module:
    """The text part of a transformers model, CPU, float32, eval."""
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
        raise _offline_error("model", source, "weights" if weights != "pretrained" else "model", err,
                             "transformers.AutoModel.from_pretrained") from None
    return text_part(net).float().eval()


def load_hf_tokenizer(source: str):
    """A tokenizer from a hub name, a local directory or a ``vocab.txt`` file (one per source per process)."""
    tf = _transformers()
    key = source_id(source)
    with _lock:
        if key in _tokenizers:
            return _tokenizers[key]
        if os.path.isfile(source):
            tok = tf.BertTokenizer(source, do_lower_case=True)
        else:
            try:
                tok = tf.AutoTokenizer.from_pretrained(source)
            except (OSError, ValueError) as err:
                if os.path.isdir(source):
                    raise ValueError(f"{source}: cannot load a tokenizer from this directory: {err}") from err
                raise _offline_error("tokenizer", source, "tokenizer", err,
                                     "transformers.AutoTokenizer.from_pretrained") from None
        _tokenizers[key] = tok
        return tok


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


def _pool(hidden: torch.Tensor, mask: torch.Tensor, pooling: str) -> torch.Tensor:
    if pooling == "cls":
        return hidden[:, 0]
    if pooling == "eos":
        last = mask.long().sum(dim=1).clamp_min(1) - 1
        return hidden[torch.arange(hidden.shape[0], device=hidden.device), last]
    weights = mask.to(hidden.dtype).unsqueeze(-1)
    return (hidden * weights).sum(dim=1) / weights.sum(dim=1).clamp_min(1.0)


def _pad(rows: list[torch.Tensor], value=0) -> torch.Tensor:
    return torch.nn.utils.rnn.pad_sequence(rows, batch_first=True, padding_value=value)


@TEXT_ENCODERS.register("hf_text")
class HFText(FrozenHolder):
    """A transformers text encoder: ``sentence [B, dim]`` (pooled, optionally projected),
    ``tokens [B, T, hidden]``, ``mask [B, T]`` (true on real tokens). Frozen: the pooled and token
    features of each distinct string are computed once per device and shared."""

    validate_spec = staticmethod(_validate)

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
            self._hold(shared_model(family, source, lambda: load_hf_text(model, weights, config, seeded=True),
                                    device="cpu"))
            net = self.shared
        else:
            self._hold(None)
            self.net = load_hf_text(model, weights, config)
            net = self.net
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
            self._tokenizer_ref.value = load_hf_tokenizer(self.tokenizer_source)
        return self._tokenizer_ref.value

    @property
    def device(self) -> torch.device:
        if self.frozen:
            return self.shared_entry.device
        return next(self.net.parameters()).device

    def _tokenize_uncached(self, texts: list[str]) -> list[tuple]:
        rows = []
        for text in texts:
            ids = self.tokenizer(text, add_special_tokens=True)["input_ids"]
            if self.max_length is not None and len(ids) > self.max_length:
                raise ValueError(f"instruction is {len(ids)} tokens long, longer than {self.model_name}'s "
                                 f"{self.max_length}: {text!r}")
            if self.vocab_size is not None and ids and max(ids) >= self.vocab_size:
                raise ValueError(f"tokenizer {self.tokenizer_source!r} produced token id {max(ids)} but the model's "
                                 f"vocabulary has {self.vocab_size} entries: tokenizer and model do not match")
            rows.append((torch.tensor(ids, dtype=torch.long),))
        return rows

    def tokenize(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(ids [B, T], mask [B, T] bool), right-padded to the longest, on the CPU."""
        texts = check_texts(texts, type(self).__name__)
        rows = cached_rows(self._ids, texts, self._tokenize_uncached)
        ids = [r[0] for r in rows]
        lengths = torch.tensor([len(i) for i in ids])
        padded = _pad(ids, self.tokenizer.pad_token_id or 0)
        mask = torch.arange(padded.shape[1])[None, :] < lengths[:, None]
        return padded, mask

    def _run(self, net: nn.Module, texts: list[str]):
        ids, mask = self.tokenize(texts)
        device = next(net.parameters()).device
        ids, mask = ids.to(device), mask.to(device)
        hidden = net(input_ids=ids, attention_mask=mask.long()).last_hidden_state.float()
        return _pool(hidden, mask, self.pooling), hidden, mask

    def _encode_uncached(self, texts: list[str]) -> list[tuple]:
        with torch.no_grad():
            pooled, hidden, mask = self._run(self.shared, texts)
        rows = []
        for i in range(len(texts)):
            n = int(mask[i].sum())
            rows.append((pooled[i].clone(), hidden[i, :n].clone(), mask[i, :n].clone()))
        return rows

    def encode(self, texts: list[str]) -> TextFeatures:
        texts = check_texts(texts, type(self).__name__)
        device = self.projection.weight.device if self.projection is not None else self.device
        if not texts:
            return TextFeatures(torch.zeros(0, self.dim, device=device), torch.zeros(0, 0, self.token_dim, device=device),
                                torch.zeros(0, 0, dtype=torch.bool, device=device))
        if self.frozen:
            cache = self.shared_entry.cache(f"hf_text:{self.pooling}:{source_id(self.tokenizer_source)}")
            rows = cached_rows(cache, texts, self._encode_uncached)
            pooled = torch.stack([r[0] for r in rows])
            tokens, mask = _pad([r[1] for r in rows]), _pad([r[2] for r in rows], False)
        else:
            pooled, tokens, mask = self._run(self.net, texts)
        if self.projection is not None:
            pooled = self.projection(pooled.to(self.projection.weight.dtype))
        return TextFeatures(pooled.float(), tokens, mask)

    def extra_repr(self) -> str:
        return (f"model={self.model_name!r}, weights={self.weights!r}, pooling={self.pooling!r}, "
                f"frozen={self.frozen}")
