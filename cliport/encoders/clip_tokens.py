"""What the CLIP-style text encoders (``clip_text``, ``open_clip_text``) share: fixed-context
token ids (cached), one run of the text tower giving the projected sentence and the final token
features, the mask of non-padding tokens, and, when the tower is frozen, the features of each
distinct string computed once per device and shared.

This module imports torch only; the encoders load their models themselves.
"""
from __future__ import annotations

import torch

from cliport.features import TextFeatures

from .shared import cached_rows, check_texts

__all__ = ["ClipStyleText"]


class ClipStyleText:
    """Mixin of the CLIP-style text encoders. The class provides ``tokenize(texts)`` (ids
    ``[B, context_length]``), ``context_length``, ``dim``, ``token_dim``, ``frozen``,
    ``shared``/``shared_entry`` (the frozen tower, see
    :class:`~cliport.encoders.shared.FrozenHolder`), ``device``, and the methods
    ``_text_features(net, ids)`` (sentence ``[B, dim]``, tokens ``[B, T, token_dim]``),
    ``_trainable_net()`` (the tower when not frozen), ``_features_key()`` (the key of the shared
    feature cache) and the property ``pad_id``."""

    def _encode_uncached(self, texts: list[str]) -> list[tuple]:
        """Per string (sentence, tokens, mask) from the frozen tower, on its device."""
        ids = self.tokenize(texts).to(self.device)
        with torch.no_grad():
            sentence, tokens = self._text_features(self.shared, ids)
        mask = ids != self.pad_id
        return [(sentence[i].clone(), tokens[i].clone(), mask[i].clone()) for i in range(len(texts))]

    def encode(self, texts: list[str]) -> TextFeatures:
        texts = check_texts(texts, type(self).__name__)
        if not texts:
            device = self.device
            return TextFeatures(torch.zeros(0, self.dim, device=device),
                                torch.zeros(0, self.context_length, self.token_dim, device=device),
                                torch.zeros(0, self.context_length, dtype=torch.bool, device=device))
        if self.frozen:
            rows = cached_rows(self.shared_entry.cache(self._features_key()), texts, self._encode_uncached)
            return TextFeatures(torch.stack([r[0] for r in rows]), torch.stack([r[1] for r in rows]),
                                torch.stack([r[2] for r in rows]))
        ids = self.tokenize(texts).to(self.device)
        sentence, tokens = self._text_features(self._trainable_net(), ids)
        return TextFeatures(sentence, tokens, ids != self.pad_id)
