"""What the transformers text encoders (``distilbert``, ``hf_text``) share: token ids per
instruction (cached, checked against the model's length and vocabulary), right-padded with a
mask; one run of the model; the pooled sentence vector; and, when the model is frozen, the
features of each distinct string computed once per device and shared.

This module imports torch only; the encoders load transformers themselves.
"""
from __future__ import annotations

import torch
from torch import nn

from cliport.features import TextFeatures

from .shared import cached_rows, check_texts

__all__ = ["TransformersText", "pad_rows", "pool"]


def pad_rows(rows: list[torch.Tensor], value=0) -> torch.Tensor:
    """Right-pad 1-D (or [T, D]) rows to the longest: ``[B, T, ...]``."""
    return torch.nn.utils.rnn.pad_sequence(rows, batch_first=True, padding_value=value)


def pool(hidden: torch.Tensor, mask: torch.Tensor, pooling: str) -> torch.Tensor:
    """The sentence vector of ``hidden [B, T, D]``: ``cls`` (first token), ``mean`` (over the
    tokens where ``mask`` is true) or ``eos`` (the last true token)."""
    if pooling == "cls":
        return hidden[:, 0]
    if pooling == "eos":
        last = mask.long().sum(dim=1).clamp_min(1) - 1
        return hidden[torch.arange(hidden.shape[0], device=hidden.device), last]
    weights = mask.to(hidden.dtype).unsqueeze(-1)
    return (hidden * weights).sum(dim=1) / weights.sum(dim=1).clamp_min(1.0)


class TransformersText:
    """Mixin of the transformers text encoders. The class provides ``tokenizer``,
    ``tokenizer_source``, ``model_label`` (for messages), ``max_length`` and ``vocab_size``
    (``None``: unchecked), ``pooling``, ``projection`` (an ``nn.Linear`` or ``None``), ``dim``,
    ``token_dim``, ``frozen``, ``shared``/``shared_entry`` (the frozen model, see
    :class:`~cliport.encoders.shared.FrozenHolder`), ``device``, an ``LRUCache`` ``_ids``, and
    the methods ``_trainable_net()`` (the model when not frozen) and ``_features_key()`` (the
    key of the shared feature cache)."""

    def _tokenize_uncached(self, texts: list[str]) -> list[tuple]:
        rows = []
        for text in texts:
            ids = self.tokenizer(text, add_special_tokens=True)["input_ids"]
            if self.max_length is not None and len(ids) > self.max_length:
                raise ValueError(f"instruction is {len(ids)} tokens long, longer than {self.model_label}'s "
                                 f"{self.max_length}: {text!r}")
            if self.vocab_size is not None and ids and max(ids) >= self.vocab_size:
                raise ValueError(f"tokenizer {self.tokenizer_source!r} produced token id {max(ids)} but the model's "
                                 f"vocabulary has {self.vocab_size} entries: tokenizer and model do not match")
            rows.append((torch.tensor(ids, dtype=torch.long),))
        return rows

    def tokenize(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(input ids [B, T], attention mask [B, T] bool), right-padded to the longest, on the CPU."""
        texts = check_texts(texts, type(self).__name__)
        rows = cached_rows(self._ids, texts, self._tokenize_uncached)
        ids = [r[0] for r in rows]
        lengths = torch.tensor([len(i) for i in ids])
        padded = pad_rows(ids, self.tokenizer.pad_token_id or 0)
        mask = torch.arange(padded.shape[1])[None, :] < lengths[:, None]
        return padded, mask

    def _run(self, net: nn.Module, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ids, mask = self.tokenize(texts)
        device = next(net.parameters()).device
        ids, mask = ids.to(device), mask.to(device)
        hidden = net(input_ids=ids, attention_mask=mask.long()).last_hidden_state.float()
        return pool(hidden, mask, self.pooling), hidden, mask

    def _encode_uncached(self, texts: list[str]) -> list[tuple]:
        """Per string (pooled [D], tokens [T, D], mask [T]) from the frozen model."""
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
            rows = cached_rows(self.shared_entry.cache(self._features_key()), texts, self._encode_uncached)
            pooled = torch.stack([r[0] for r in rows])
            tokens, mask = pad_rows([r[1] for r in rows]), pad_rows([r[2] for r in rows], False)
        else:
            pooled, tokens, mask = self._run(self._trainable_net(), texts)
        if self.projection is not None:
            pooled = self.projection(pooled.to(self.projection.weight.dtype))
        return TextFeatures(pooled.float(), tokens, mask)
