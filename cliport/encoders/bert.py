"""DistilBERT instruction encoder, the text encoder of the RN50-BERT ablations: ``hf_text`` with
the original's choices.

The sentence feature is the mean of DistilBERT's last hidden state over all tokens ([CLS] and
[SEP] included), passed through a trainable ``Linear(768, projection)``; token features are the
768-d hidden states with a mask that is true on every real token (all ones per instruction, as
in the original; false only on batch padding).

``weights`` is a Hugging Face hub name (through transformers' own cache), a local directory
written by ``save_pretrained``, or ``None`` for a randomly initialised DistilBERT of the default
configuration (the "untrained" variant). ``tokenizer`` is a hub name, a local directory, or a
``vocab.txt`` file; it is loaded when the encoder is built, so a missing one fails there.
transformers is optional: ``pip install cliport[bert]``.
"""
from __future__ import annotations

import os
from typing import Annotated

import torch

from cliport.registry import TEXT_ENCODERS, Range, SpecError, join_path

from .hf_text import HFText

__all__ = ["DistilBert", "DISTILBERT"]

#: The original's DistilBERT (hub name), its default weights and tokenizer.
DISTILBERT = "distilbert-base-uncased"


def _validate(resolved: dict, path: str) -> None:
    weights = resolved.get("weights")
    if weights is not None and os.path.exists(weights) and not os.path.isdir(weights):
        raise SpecError(join_path(path, "weights"),
                        f"{weights}: DistilBERT weights must be a directory written by save_pretrained (or a hub "
                        f"name, or null for random weights)")


@TEXT_ENCODERS.register("distilbert")
class DistilBert(HFText):
    """DistilBERT + mean pooling + trainable projection: ``sentence [B, projection]``,
    ``tokens [B, T, 768]``, ``mask [B, T]``. Frozen: the pooled features of each distinct string
    are computed once per device and shared; the projection runs after the cache lookup."""

    validate_spec = staticmethod(_validate)
    net_name = "bert"  # the trained model's parameters are ``bert.*``
    model_option = "weights"
    tokenizer_class = "DistilBertTokenizer"
    model_label = "DistilBERT"

    def __init__(
        self,
        *,
        weights: str | None = DISTILBERT,
        tokenizer: str = DISTILBERT,
        frozen: bool = True,
        projection: Annotated[int, Range(min=1)] = 1024,
    ):
        if weights is None:  # DistilBERT's default configuration, no file needed
            super().__init__(model=DISTILBERT, weights=None, config={"model_type": "distilbert"}, tokenizer=tokenizer,
                             pooling="mean", projection=projection, frozen=frozen)
        else:
            super().__init__(model=weights, weights="pretrained", tokenizer=tokenizer, pooling="mean",
                             projection=projection, frozen=frozen)
        self.weights = weights
        self.tokenizer  # noqa: B018 - loaded now: a missing tokenizer fails when the encoder is built

    @property
    def device(self) -> torch.device:
        return self.projection.weight.device

    def extra_repr(self) -> str:
        return f"weights={self.weights!r}, tokenizer={self.tokenizer_source!r}, frozen={self.frozen}"
