"""Fusion operations: combine a feature map ``x1`` with a second map or a vector ``x2``.

Shapes (every op):

* ``x1``: ``[N, C, H, W]`` with ``C == channels``.
* ``x2`` as a map: ``[M, C2, H, W]`` where ``M`` divides ``N`` (``M == N`` usually; a map with
  fewer rows is repeated per sample, interleaved, like a vector). ``C2 == C`` except for
  ``concat`` (any ``C2``) and ``conv_lat`` (``C2 == lateral_channels``).
* ``x2`` as a vector: ``[B, D]`` where ``B`` divides ``N`` (``N = B * R`` when the R rotations
  of each sample are folded into the batch, index ``b * R + r``). When the parent passes
  ``vector_dim`` (= D) the op owns a ``Linear(D, C)`` projection (``Linear(D, lateral_channels)``
  for ``conv_lat``) applied first; without one, ``D`` must already equal the channel count the
  op expects. The (projected) vector is then repeated over the rotations
  (:func:`cliport.features.expand_batch`) and tiled over the H x W positions.
* Output: ``[N, out_channels, H, W]``; ``out_channels == channels`` for every op except
  ``concat`` (``channels + C2``) and the ops that take a derived ``out_channels``.

Every op exposes ``out_channels`` (int) so a parent can size what follows.
"""
from __future__ import annotations

from typing import Annotated

import torch
import torch.nn.functional as F
from torch import nn

from cliport.features import expand_batch
from cliport.registry import DERIVED, FUSIONS, Range, SpecError, current_path, join_path

__all__ = [
    "Fusion",
    "FusionAdd",
    "FusionMult",
    "FusionMax",
    "FusionConcat",
    "FusionConv",
    "FusionConvLat",
    "FusionDeepConv",
    "FusionFiLM",
    "tile_like",
]


def tile_like(x2: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """Bring ``x2`` (a vector ``[B, D]`` or a map ``[M, D, H, W]``) to ``[N, D, H, W]`` of ``x1``.

    Vectors are repeated over the rotation batch (interleaved) and over space; maps with
    fewer rows than ``x1`` are repeated over the rotation batch. The result is a broadcast
    view where possible (no copy of the spatial tiling).
    """
    n, _, h, w = x1.shape
    if x2.dim() == 2:
        x2 = expand_batch(x2, n)
        return x2[:, :, None, None].expand(-1, -1, h, w)
    if x2.dim() != 4:
        raise ValueError(f"fusion: x2 must be a vector [B, D] or a map [N, C, H, W], got shape {tuple(x2.shape)}")
    if x2.shape[-2:] != x1.shape[-2:]:
        raise ValueError(
            f"fusion: map x2 has spatial size {tuple(x2.shape[-2:])}, x1 has {tuple(x1.shape[-2:])}"
        )
    return expand_batch(x2, n)


#: The channel count of x1, derived by the parent that builds a fusion.
Channels = Annotated[int, DERIVED, Range(min=1)]


class Fusion(nn.Module):
    """Base class: holds ``channels``, the optional vector projection and ``out_channels``.

    ``proj_dim`` is the width the projection maps to (``channels`` unless a subclass says
    otherwise). Subclasses implement :meth:`fuse` on two tensors of equal [N, *, H, W] layout.
    """

    def __init__(self, channels: int, vector_dim: int | None, proj_dim: int | None = None):
        super().__init__()
        self.channels = channels
        self.vector_dim = vector_dim
        self.proj_dim = channels if proj_dim is None else proj_dim
        self.proj = nn.Linear(vector_dim, self.proj_dim) if vector_dim is not None else None
        self.out_channels = channels

    def _check_x1(self, x1: torch.Tensor) -> None:
        if x1.dim() != 4 or x1.shape[1] != self.channels:
            raise ValueError(
                f"{type(self).__name__}: x1 must be [N, {self.channels}, H, W], got {tuple(x1.shape)}"
            )

    def prepare(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """Project (vectors, when a projection exists) and tile x2 to x1's batch and size."""
        self._check_x1(x1)
        if x2.dim() == 2 and self.proj is not None:
            if x2.shape[1] != self.vector_dim:
                raise ValueError(
                    f"{type(self).__name__}: vector x2 must be [B, {self.vector_dim}], got {tuple(x2.shape)}"
                )
            if not torch.is_autocast_enabled(x2.device.type) and x2.dtype != self.proj.weight.dtype:
                x2 = x2.to(self.proj.weight.dtype)
            x2 = self.proj(x2)
        return tile_like(x2, x1)

    def _check_width(self, x2: torch.Tensor, width: int) -> None:
        if x2.shape[1] != width:
            raise ValueError(
                f"{type(self).__name__}: x2 has {x2.shape[1]} channels after projection, expected {width}"
                + ("" if self.proj is not None else " (pass vector_dim to project a vector)")
            )

    def forward(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        x2 = self.prepare(x1, x2)
        return self.fuse(x1, x2)

    def fuse(self, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError


@FUSIONS.register("add")
class FusionAdd(Fusion):
    """``x1 + x2``. Output ``[N, C, H, W]``."""

    def __init__(self, *, channels: Channels, vector_dim: Annotated[int | None, DERIVED] = None):
        super().__init__(channels, vector_dim)

    def fuse(self, x1, x2):
        self._check_width(x2, self.channels)
        return x1 + x2


@FUSIONS.register("mult")
class FusionMult(Fusion):
    """Hadamard product ``x1 * x2`` (the paper's language conditioning). Output ``[N, C, H, W]``."""

    def __init__(self, *, channels: Channels, vector_dim: Annotated[int | None, DERIVED] = None):
        super().__init__(channels, vector_dim)

    def fuse(self, x1, x2):
        self._check_width(x2, self.channels)
        return x1 * x2


@FUSIONS.register("max")
class FusionMax(Fusion):
    """Element-wise ``max(x1, x2)``. Output ``[N, C, H, W]``."""

    def __init__(self, *, channels: Channels, vector_dim: Annotated[int | None, DERIVED] = None):
        super().__init__(channels, vector_dim)

    def fuse(self, x1, x2):
        self._check_width(x2, self.channels)
        return torch.maximum(x1, x2)


@FUSIONS.register("concat")
class FusionConcat(Fusion):
    """Channel concatenation ``[x1; x2]``. Output ``[N, C + C2, H, W]``.

    ``out_channels`` is ``channels + x2_channels``; ``x2_channels`` (derived) defaults to
    ``channels`` (a map like x1, or a vector projected to ``channels``).
    """

    def __init__(
        self,
        *,
        channels: Channels,
        vector_dim: Annotated[int | None, DERIVED] = None,
        x2_channels: Annotated[int | None, DERIVED] = None,
    ):
        super().__init__(channels, vector_dim)
        self.x2_channels = channels if x2_channels is None else x2_channels
        if vector_dim is not None and x2_channels is not None and x2_channels != channels:
            raise SpecError(join_path(current_path(), "x2_channels"),
                            f"a projected vector has channels={channels} channels; the parent passes {x2_channels}")
        self.out_channels = channels + self.x2_channels

    def fuse(self, x1, x2):
        self._check_width(x2, self.x2_channels)
        return torch.cat([x1, x2.to(x1.dtype)], dim=1)


@FUSIONS.register("conv")
class FusionConv(Fusion):
    """ReLU on ``[x1; x2]`` then a 1x1 conv 2C -> out (no bias; out defaults to C).

    The default fusion of the transport streams' outputs. Output ``[N, out_channels, H, W]``.
    """

    def __init__(
        self,
        *,
        channels: Channels,
        vector_dim: Annotated[int | None, DERIVED] = None,
        out_channels: Annotated[int | None, DERIVED] = None,
    ):
        super().__init__(channels, vector_dim)
        self.out_channels = channels if out_channels is None else out_channels
        self.conv = nn.Conv2d(2 * channels, self.out_channels, kernel_size=1, bias=False)

    def fuse(self, x1, x2):
        self._check_width(x2, self.channels)
        return self.conv(F.relu(torch.cat([x1, x2.to(x1.dtype)], dim=1)))


@FUSIONS.register("conv_lat")
class FusionConvLat(Fusion):
    """Lateral fusion: ReLU on ``[x1; lat]`` then a 1x1 conv (C + C_lat) -> out, no bias.

    ``lat`` is ``[N, lateral_channels, H, W]`` (a spatial-stream lateral). ``out_channels``
    defaults to C. A vector x2 is projected to ``lateral_channels`` (when ``vector_dim`` is
    given) and tiled. Output ``[N, out_channels, H, W]``.
    """

    def __init__(
        self,
        *,
        channels: Channels,
        lateral_channels: Annotated[int | None, DERIVED] = None,
        vector_dim: Annotated[int | None, DERIVED] = None,
        out_channels: Annotated[int | None, DERIVED] = None,
    ):
        self_lateral = channels if lateral_channels is None else lateral_channels
        super().__init__(channels, vector_dim, proj_dim=self_lateral)
        self.lateral_channels = self_lateral
        self.out_channels = channels if out_channels is None else out_channels
        self.conv = nn.Conv2d(channels + self_lateral, self.out_channels, kernel_size=1, bias=False)

    def fuse(self, x1, x2):
        self._check_width(x2, self.lateral_channels)
        return self.conv(F.relu(torch.cat([x1, x2.to(x1.dtype)], dim=1)))


@FUSIONS.register("deep_conv")
class FusionDeepConv(Fusion):
    """On ``[x1; x2]``: ReLU, 1x1 conv 2C->C, ReLU, 1x1 conv C->C, ReLU, 1x1 conv C->out (no biases).

    Output ``[N, out_channels, H, W]`` (out defaults to C).
    """

    def __init__(
        self,
        *,
        channels: Channels,
        vector_dim: Annotated[int | None, DERIVED] = None,
        out_channels: Annotated[int | None, DERIVED] = None,
    ):
        super().__init__(channels, vector_dim)
        self.out_channels = channels if out_channels is None else out_channels
        c = channels
        self.conv = nn.Sequential(
            nn.ReLU(),
            nn.Conv2d(2 * c, c, kernel_size=1, bias=False),
            nn.ReLU(),
            nn.Conv2d(c, c, kernel_size=1, bias=False),
            nn.ReLU(),
            nn.Conv2d(c, self.out_channels, kernel_size=1, bias=False),
        )

    def fuse(self, x1, x2):
        self._check_width(x2, self.channels)
        return self.conv(torch.cat([x1, x2.to(x1.dtype)], dim=1))


@FUSIONS.register("film")
class FusionFiLM(Fusion):
    """FiLM: ``x1 * gamma(x2) + beta(x2)`` (not residual, as in the original).

    With ``vector_dim`` (a vector x2 ``[B, D]``): gamma and beta are ``Linear(D, C)`` each.
    Without it (a map x2 ``[N, C, H, W]``): gamma and beta are 1x1 convs C -> C each, i.e.
    per-position FiLM. There is no separate projection. Output ``[N, C, H, W]``.
    """

    def __init__(self, *, channels: Channels, vector_dim: Annotated[int | None, DERIVED] = None):
        super().__init__(channels, None)
        self.vector_dim = vector_dim
        if vector_dim is not None:
            self.gamma = nn.Linear(vector_dim, channels)
            self.beta = nn.Linear(vector_dim, channels)
        else:
            self.gamma = nn.Conv2d(channels, channels, kernel_size=1)
            self.beta = nn.Conv2d(channels, channels, kernel_size=1)

    def forward(self, x1, x2):
        self._check_x1(x1)
        want_vector = self.vector_dim is not None
        if (x2.dim() == 2) != want_vector:
            raise ValueError(
                "FusionFiLM: built for a "
                + (f"vector x2 [B, {self.vector_dim}]" if want_vector else f"map x2 [N, {self.channels}, H, W]")
                + f", got shape {tuple(x2.shape)}"
            )
        if want_vector and not torch.is_autocast_enabled(x2.device.type) and x2.dtype != self.gamma.weight.dtype:
            x2 = x2.to(self.gamma.weight.dtype)
        gamma, beta = self.gamma(x2), self.beta(x2)
        return x1 * tile_like(gamma, x1) + tile_like(beta, x1)
