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
import threading
from typing import Annotated

import torch
from torch import nn

from cliport.features import TextFeatures
from cliport.registry import TEXT_ENCODERS, Range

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

__all__ = ["DistilBert", "load_distilbert", "load_bert_tokenizer"]

_FAMILY = "transformers:distilbert"
_tokenizers: dict[tuple, object] = {}
_tokenizers_lock = threading.Lock()


def _transformers():
    try:
        import transformers
    except ImportError as err:
        raise ImportError(
            "the distilbert text encoder needs the 'transformers' package: pip install cliport[bert]"
        ) from err
    return transformers


def _hf_cache_dir() -> str:
    try:
        from huggingface_hub import constants

        return str(constants.HF_HUB_CACHE)
    except ImportError:  # pragma: no cover
        return "the Hugging Face hub cache"


def _missing(what: str, name: str, option: str, err: Exception, example: str) -> WeightsNotFoundError:
    return WeightsNotFoundError(
        f"DistilBERT {what} {name!r} is not available: transformers looks for it in the Hugging Face hub cache "
        f"({_hf_cache_dir()}) and could not download it ({str(err).splitlines()[0] if str(err) else type(err).__name__}). "
        f"Download it once with network access (python -c \"import transformers; {example}('{name}')\"), "
        f"or set the spec option '{spec_option_path(option)}' to a local "
        + ("directory written by save_pretrained." if option == "weights" else
           "directory written by save_pretrained or a vocab.txt file.")
    )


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
    key = source_id(tokenizer)
    with _tokenizers_lock:
        if key in _tokenizers:
            return _tokenizers[key]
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
        _tokenizers[key] = tok
        return tok


def _mean_pool(hidden: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    weights = mask.to(hidden.dtype).unsqueeze(-1)
    return (hidden * weights).sum(dim=1) / weights.sum(dim=1).clamp_min(1.0)


def _pad_stack(rows: list[torch.Tensor], value=0) -> torch.Tensor:
    return torch.nn.utils.rnn.pad_sequence(rows, batch_first=True, padding_value=value)


@TEXT_ENCODERS.register("distilbert")
class DistilBert(FrozenHolder):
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

    def _tokenize_uncached(self, texts: list[str]) -> list[tuple]:
        rows = []
        for text in texts:
            ids = self.tokenizer(text, add_special_tokens=True)["input_ids"]
            if len(ids) > self.max_length:
                raise ValueError(
                    f"instruction is {len(ids)} tokens long, longer than DistilBERT's {self.max_length}: {text!r}"
                )
            if max(ids) >= self.vocab_size:
                raise ValueError(
                    f"tokenizer {self.tokenizer_source!r} produced token id {max(ids)} but the model's vocabulary "
                    f"has {self.vocab_size} entries: tokenizer and weights do not match"
                )
            rows.append((torch.tensor(ids, dtype=torch.long),))
        return rows

    def tokenize(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(input ids [B, T], attention mask [B, T] bool), padded to the longest, on the CPU."""
        texts = check_texts(texts, type(self).__name__)
        rows = cached_rows(self._ids, texts, self._tokenize_uncached)
        ids = [r[0] for r in rows]
        lengths = torch.tensor([len(i) for i in ids])
        padded = _pad_stack(ids, self.tokenizer.pad_token_id or 0)
        mask = torch.arange(padded.shape[1])[None, :] < lengths[:, None]
        return padded, mask

    def _run(self, bert: nn.Module, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ids, mask = self.tokenize(texts)
        device = next(bert.parameters()).device
        ids, mask = ids.to(device), mask.to(device)
        hidden = bert(input_ids=ids, attention_mask=mask.long()).last_hidden_state.float()
        return _mean_pool(hidden, mask), hidden, mask

    def _encode_uncached(self, texts: list[str]) -> list[tuple]:
        """Per-string (pooled [768], tokens [T, 768], mask [T]) from the frozen model."""
        with torch.no_grad():
            pooled, hidden, mask = self._run(self.shared, texts)
        rows = []
        for i in range(len(texts)):
            n = int(mask[i].sum())
            rows.append((pooled[i].clone(), hidden[i, :n].clone(), mask[i, :n].clone()))
        return rows

    def encode(self, texts: list[str]) -> TextFeatures:
        texts = check_texts(texts, type(self).__name__)
        if not texts:
            device = self.device
            return TextFeatures(torch.zeros(0, self.dim, device=device), torch.zeros(0, 0, self.token_dim, device=device),
                                torch.zeros(0, 0, dtype=torch.bool, device=device))
        if self.frozen:
            cache = self.shared_entry.cache(f"distilbert:{self._tokenizer_id}")
            rows = cached_rows(cache, texts, self._encode_uncached)
            pooled = torch.stack([r[0] for r in rows])
            tokens = _pad_stack([r[1] for r in rows])
            mask = _pad_stack([r[2] for r in rows], False)
        else:
            pooled, tokens, mask = self._run(self.bert, texts)
        sentence = self.projection(pooled.to(self.projection.weight.dtype))
        return TextFeatures(sentence.float(), tokens, mask)

    def extra_repr(self) -> str:
        return f"weights={self.weights!r}, tokenizer={self.tokenizer_source!r}, frozen={self.frozen}"
