"""DistilBERT instruction encoder (transformers), the text encoder of the RN50-BERT ablations.

The sentence feature is the mean of DistilBERT's last hidden state over all tokens ([CLS] and
[SEP] included), passed through a trainable ``Linear(768, projection)``; token features are the
768-d hidden states with a mask that is true on every real token (all ones per instruction, as
in the original; false only on batch padding).

``weights`` is a Hugging Face hub name (through transformers' own cache), a local directory
written by ``save_pretrained``, or ``None`` for a randomly initialised
``DistilBertModel(DistilBertConfig())`` (the "untrained" variant). ``tokenizer`` is a hub name,
a local directory, or a ``vocab.txt`` file. transformers is optional: ``pip install cliport[bert]``.
"""
from __future__ import annotations

import os
from typing import Annotated

import torch
from torch import nn

from cliport.registry import TEXT_ENCODERS, Range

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

__all__ = ["DistilBert", "load_distilbert", "load_bert_tokenizer"]

_FAMILY = "transformers:distilbert"
_tokenizers = OncePerProcess()


def _transformers():
    try:
        import transformers
    except ImportError as err:
        raise ImportError(
            "the distilbert text encoder needs the 'transformers' package: pip install cliport[bert]"
        ) from err
    return transformers


def _missing(what: str, name: str, option: str, err: Exception, example: str) -> WeightsNotFoundError:
    return hub_download_failed(
        f"DistilBERT {what} {name!r}", "transformers", err, f"import transformers; {example}('{name}')", option,
        "a local directory written by save_pretrained." if option == "weights" else
        "a local directory written by save_pretrained or a vocab.txt file.")


def load_distilbert(weights: str | None, *, seeded: bool = False) -> nn.Module:
    """A ``DistilBertModel`` on the CPU in float32 (eval mode)."""
    tf = _transformers()
    if weights is None:
        build = lambda: tf.DistilBertModel(tf.DistilBertConfig())  # noqa: E731
        model = seeded_init(build) if seeded else build()
        return model.eval()
    if os.path.exists(weights):
        if not os.path.isdir(weights):
            raise ValueError(f"{weights}: DistilBERT weights must be a directory written by save_pretrained")
        try:
            model = tf.DistilBertModel.from_pretrained(weights)
        except Exception as err:
            raise ValueError(f"{weights}: cannot load a DistilBERT model from this directory: {err}") from err
        return model.float().eval()
    try:
        model = tf.DistilBertModel.from_pretrained(weights)
    except OSError as err:
        raise _missing("model", weights, "weights", err, "transformers.DistilBertModel.from_pretrained") from None
    return model.float().eval()


def _has_vocabulary(tok) -> bool:
    return len(tok.get_vocab()) > len(set(tok.all_special_tokens))


def load_bert_tokenizer(tokenizer: str):
    """A DistilBERT tokenizer from a hub name, a local directory or a ``vocab.txt`` file (one
    copy per source per process)."""
    tf = _transformers()

    def build():
        if os.path.isfile(tokenizer):
            tok = tf.DistilBertTokenizer(tokenizer, do_lower_case=True)  # positional: vocab_file (v4) or vocab (v5)
            if not _has_vocabulary(tok):
                raise ValueError(f"{tokenizer}: no vocabulary in this file (expected one token per line)")
        elif os.path.isdir(tokenizer):
            try:
                tok = tf.DistilBertTokenizer.from_pretrained(tokenizer)
            except Exception as err:
                raise ValueError(f"{tokenizer}: cannot load a DistilBERT tokenizer from this directory: {err}") from err
            if not _has_vocabulary(tok):
                raise ValueError(f"{tokenizer}: no tokenizer vocabulary (vocab.txt or tokenizer.json) in this directory")
        else:
            try:
                tok = tf.DistilBertTokenizer.from_pretrained(tokenizer)
                if not _has_vocabulary(tok):
                    # transformers builds an empty tokenizer when no vocabulary file was found
                    raise OSError("no vocabulary file found")
            except OSError as err:
                raise _missing("tokenizer", tokenizer, "tokenizer", err,
                               "transformers.DistilBertTokenizer.from_pretrained") from None
        return tok

    return _tokenizers.get(source_id(tokenizer), build)


@TEXT_ENCODERS.register("distilbert")
class DistilBert(TransformersText, FrozenHolder):
    """DistilBERT + mean pooling + trainable projection: ``sentence [B, projection]``,
    ``tokens [B, T, 768]``, ``mask [B, T]``. Frozen: the pooled features of each distinct string
    are computed once per device and shared; the projection runs after the cache lookup."""

    def __init__(
        self,
        *,
        weights: str | None = "distilbert-base-uncased",
        tokenizer: str = "distilbert-base-uncased",
        frozen: bool = True,
        projection: Annotated[int, Range(min=1)] = 1024,
    ):
        super().__init__()
        self.weights = weights
        self.frozen = frozen
        self.tokenizer_source = tokenizer
        self._tokenizer_ref = Ref(load_bert_tokenizer(tokenizer))
        self._tokenizer_id = source_id(tokenizer)
        if frozen:
            self._hold(shared_model(_FAMILY, source_id(weights), lambda: load_distilbert(weights, seeded=True),
                                    device="cpu"))
            bert = self.shared
        else:
            self._hold(None)
            self.bert = load_distilbert(weights)
            bert = self.bert
        self.token_dim = bert.config.dim
        self.max_length = bert.config.max_position_embeddings
        self.vocab_size = bert.config.vocab_size
        self.dim = projection
        self.projection = nn.Linear(self.token_dim, projection)
        self._ids = LRUCache()

    @property
    def tokenizer(self):
        """The DistilBERT tokenizer (shared, not copied with the module)."""
        return self._tokenizer_ref.value

    @property
    def device(self) -> torch.device:
        return self.projection.weight.device

    #: the sentence vector: the mean over every real token, as the original
    pooling = "mean"
    model_label = "DistilBERT"

    def _trainable_net(self) -> nn.Module:
        return self.bert

    def _features_key(self) -> str:
        return f"distilbert:{self._tokenizer_id}"

    def extra_repr(self) -> str:
        return f"weights={self.weights!r}, tokenizer={self.tokenizer_source!r}, frozen={self.frozen}"
