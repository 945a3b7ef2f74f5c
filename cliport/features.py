"""Small data types passed between components."""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class TextFeatures:
    """Encoded instructions for a batch of B strings.

    ``sentence`` [B, dim] is the sentence feature, ``tokens`` [B, T, token_dim] the per-token
    features and ``mask`` [B, T] (bool) marks real tokens.
    """

    sentence: torch.Tensor
    tokens: torch.Tensor | None = None
    mask: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.sentence.shape[0]

    def to(self, *args, **kwargs) -> "TextFeatures":
        move = lambda t: None if t is None else t.to(*args, **kwargs)  # noqa: E731
        return TextFeatures(move(self.sentence), move(self.tokens), move(self.mask))


def expand_batch(t: torch.Tensor, n: int) -> torch.Tensor:
    """Repeat each of t's B rows n/B times, interleaved (row b*R + r comes from row b).

    This is how per-sample conditioning meets a batch whose rotations are folded into the
    batch dimension. ``n`` must be a multiple of B.
    """
    b = t.shape[0]
    if n == b:
        return t
    if n % b:
        raise ValueError(f"cannot expand a batch of {b} to {n} rows: {n} is not a multiple of {b}")
    return t.repeat_interleave(n // b, dim=0)
