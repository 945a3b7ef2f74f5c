"""Cross-correlation of per-sample kernel banks with per-sample feature maps (the transport head).

``key`` is ``[B, C, Hk, Wk]``, ``kernels`` ``[B*R, C, kh, kw]`` (row ``b*R + r`` belongs to sample
``b``). The *valid* cross-correlation is::

    out[b, r, u, v] = sum_{c, i, j} key[b, c, u + i, v + j] * kernels[b*R + r, c, i, j]

for ``0 <= u <= Hk - kh``, ``0 <= v <= Wk - kw`` (no flipping, as ``F.conv2d``).

Formulations (``method``):

* ``"direct"``: the sum above, computed by :class:`StripCorrelation`, a custom autograd function
  whose forward and both gradients are GEMMs over width-unfolded strips of the key (one GEMM
  per kernel row). oneDNN's ``conv2d`` backward for 36 kernels of 3x64x64 over a 3x384x224 map
  takes minutes on a small CPU; this runs at GEMM speed, within about 1.5x of the FLOP floor
  (about 135 GFLOP per forward + backward at batch 1; see ``bench/bench_heads.py``).
* ``"fft"``: the same correlation through ``torch.fft.rfft2`` (circular correlation at the key's
  size, which equals the valid correlation on the returned window). Fastest on CPU, but its
  rounding differs from the direct sum (relative error around 1e-6 in float32).
* ``"conv2d"``: plain ``F.conv2d`` (grouped over the batch), the reference.

:func:`transport_correlation` adds the two output conventions of the place head: ``"exact"``
(output pixel ``(u, v)`` is the correlation with the kernel centred on image pixel ``(u, v)``)
and ``"original"`` (the released code's ``conv2d(padding=p)``, bilinear resize by one pixel,
crop: reproduced exactly, without ever computing the padded map).
"""
from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

__all__ = ["correlate", "transport_correlation", "StripCorrelation", "METHODS"]

Method = Literal["direct", "fft", "conv2d"]
METHODS = ("direct", "fft", "conv2d")

def _check(key: torch.Tensor, kernels: torch.Tensor, out_size):
    if key.dim() != 4 or kernels.dim() != 4:
        raise ValueError(f"correlate: expected key [B,C,H,W] and kernels [B*R,C,kh,kw], got "
                         f"{tuple(key.shape)} and {tuple(kernels.shape)}")
    b, c, hk, wk = key.shape
    n, ck, kh, kw = kernels.shape
    if ck != c:
        raise ValueError(f"correlate: key has {c} channels, kernels have {ck}")
    if n % b:
        raise ValueError(f"correlate: {n} kernels is not a multiple of the batch size {b}")
    valid = (hk - kh + 1, wk - kw + 1)
    if valid[0] < 1 or valid[1] < 1:
        raise ValueError(f"correlate: kernel {kh}x{kw} is larger than the key {hk}x{wk}")
    if out_size is None:
        out_size = valid
    h, w = int(out_size[0]), int(out_size[1])
    if not (1 <= h <= valid[0] and 1 <= w <= valid[1]):
        raise ValueError(f"correlate: out_size {(h, w)} exceeds the valid size {valid}")
    return b, n // b, h, w


def _unfold_width(key_b: torch.Tensor, kw: int, w: int) -> torch.Tensor:
    """``key_b [C, Hk, Wk]`` -> ``U [Hk*w, C*kw]`` with ``U[(y, v), (c, j)] = key_b[c, y, v + j]``."""
    c, hk, _ = key_b.shape
    strips = key_b[:, :, : w + kw - 1].unfold(2, kw, 1)  # [C, Hk, w, kw] (a view)
    return strips.permute(1, 2, 0, 3).reshape(hk * w, c * kw)  # one copy, contiguous


class StripCorrelation(torch.autograd.Function):
    """Valid cross-correlation (see the module docstring) as GEMMs over row strips.

    For kernel row ``i`` the strip ``A_i = U[(i + u, v), :]`` is a contiguous slice of the
    width-unfolded key ``U``; then ``out += A_i @ K_i``, ``grad_K_i = A_i^T @ G`` and
    ``grad_U[rows of A_i] += G @ K_i^T``; ``grad_key`` folds ``grad_U`` back along the width.
    The unfolded key is recomputed in backward rather than stored (it is 64x the key).
    """

    @staticmethod
    def forward(ctx, key: torch.Tensor, kernels: torch.Tensor, h: int, w: int):  # noqa: D401
        bsz, c, hk, wk = key.shape
        n, _, kh, kw = kernels.shape
        r = n // bsz
        out = key.new_empty(bsz, r, h, w)
        for b in range(bsz):
            u = _unfold_width(key[b], kw, w)  # [Hk*w, C*kw]
            k = kernels[b * r:(b + 1) * r].permute(2, 1, 3, 0).reshape(kh, c * kw, r)  # [kh, C*kw, R]
            acc = torch.mm(u[: h * w], k[0])  # [h*w, R]
            for i in range(1, kh):
                acc.addmm_(u[i * w:(i + h) * w], k[i])
            out[b] = acc.t().reshape(r, h, w)
        ctx.save_for_backward(key, kernels)
        ctx.out_hw = (h, w)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        key, kernels = ctx.saved_tensors
        h, w = ctx.out_hw
        bsz, c, hk, wk = key.shape
        n, _, kh, kw = kernels.shape
        r = n // bsz
        need_key, need_kernels = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_key = torch.zeros_like(key) if need_key else None
        grad_kernels = torch.empty_like(kernels) if need_kernels else None
        for b in range(bsz):
            g = grad[b].reshape(r, h * w).t().contiguous()  # [h*w, R]
            k = kernels[b * r:(b + 1) * r].permute(2, 1, 3, 0).reshape(kh, c * kw, r)
            if need_kernels:
                u = _unfold_width(key[b], kw, w)
                gk = key.new_empty(kh, c * kw, r)
                for i in range(kh):
                    torch.mm(u[i * w:(i + h) * w].t(), g, out=gk[i])
                grad_kernels[b * r:(b + 1) * r] = gk.view(kh, c, kw, r).permute(3, 1, 0, 2)
            if need_key:
                gu = key.new_zeros(hk * w, c * kw)
                for i in range(kh):
                    gu[i * w:(i + h) * w].addmm_(g, k[i].t())
                gu = gu.view(hk, w, c, kw).permute(2, 3, 0, 1)  # [C, kw, Hk, w]
                for j in range(kw):
                    grad_key[b, :, :, j:j + w] += gu[:, j]
        return grad_key, grad_kernels, None, None


def _correlate_fft(key: torch.Tensor, kernels: torch.Tensor, r: int, h: int, w: int) -> torch.Tensor:
    b, c, hk, wk = key.shape
    key_f = torch.fft.rfft2(key, s=(hk, wk))  # [B, C, Hk, Wk//2+1]
    ker_f = torch.fft.rfft2(kernels, s=(hk, wk)).view(b, r, c, hk, -1)
    prod = torch.einsum("bchw,brchw->brhw", key_f, ker_f.conj())
    full = torch.fft.irfft2(prod, s=(hk, wk))  # circular correlation; no wrap-around for u <= Hk-kh
    return full[:, :, :h, :w]


def _correlate_conv2d(key: torch.Tensor, kernels: torch.Tensor, r: int, h: int, w: int) -> torch.Tensor:
    b, c, hk, wk = key.shape
    out = F.conv2d(key.reshape(1, b * c, hk, wk), kernels, groups=b)  # [1, B*R, valid...]
    return out.view(b, r, out.shape[-2], out.shape[-1])[:, :, :h, :w]


def correlate(key: torch.Tensor, kernels: torch.Tensor, out_size: tuple[int, int] | None = None,
              *, method: Method = "direct") -> torch.Tensor:
    """Valid cross-correlation ``[B, R, h, w]`` (the top-left ``out_size`` window of it).

    Computed in float32 (float64 inputs stay float64), whatever autocast says.
    """
    b, r, h, w = _check(key, kernels, out_size)
    dtype = torch.float64 if torch.float64 in (key.dtype, kernels.dtype) else torch.float32
    device_type = key.device.type if key.device.type in ("cpu", "cuda") else "cpu"
    with torch.autocast(device_type, enabled=False):
        key = key.to(dtype)
        kernels = kernels.to(dtype)
        if method == "direct":
            return StripCorrelation.apply(key.contiguous(), kernels.contiguous(), h, w)
        if method == "fft":
            return _correlate_fft(key, kernels, r, h, w)
        if method == "conv2d":
            return _correlate_conv2d(key, kernels, r, h, w)
    raise ValueError(f"correlate: unknown method {method!r}; valid: {', '.join(METHODS)}")


def _resize_weights(n_out: int, offset: int, size: int, device, dtype) -> torch.Tensor:
    """Weights ``a`` of the original's one-pixel bilinear resize, per output index.

    The original resizes its ``size+1`` map to ``size`` (``F.interpolate``, bilinear,
    ``align_corners=False``): output index ``d`` reads source ``d + (d + 0.5) / size``. For the
    kept window ``d = offset + t`` that is ``(1 - a_t) * valid[t] + a_t * valid[t + 1]`` with
    ``a_t = (offset + t + 0.5) / size`` (always in (0, 1)).
    """
    t = torch.arange(n_out, device=device, dtype=torch.float64)
    return ((offset + t + 0.5) / size).to(dtype)


def transport_correlation(key: torch.Tensor, kernels: torch.Tensor, out_size: tuple[int, int], *,
                          pad: int, method: Method = "direct",
                          resample: Literal["exact", "original"] = "exact") -> torch.Tensor:
    """The place head's logits ``[B, R, H, W]`` from key features of the image padded by ``pad``.

    ``key`` is ``[B, C, H + 2*pad, W + 2*pad]``, ``kernels`` ``[B*R, C, 2*pad, 2*pad]`` (crops
    centred on the pivot, centre index ``pad``).

    * ``"exact"``: ``out[u, v]`` is the correlation with the kernel centred on image pixel
      ``(u, v)``, i.e. the valid correlation's top-left ``H x W`` window.
    * ``"original"``: the released code's ``conv2d(key, kernels, padding=pad)`` (size
      ``(H+2p+1) x (W+2p+1)``), bilinear resize to ``(H+2p) x (W+2p)``, crop ``pad`` from each
      border. Reproduced as the equivalent two-tap blend of the valid correlation's
      ``(H+1) x (W+1)`` window, so nothing outside the kept window is computed.
    """
    h, w = int(out_size[0]), int(out_size[1])
    hk, wk = key.shape[-2:]
    if (hk, wk) != (h + 2 * pad, w + 2 * pad):
        raise ValueError(f"transport_correlation: key is {hk}x{wk}, expected {h + 2 * pad}x{w + 2 * pad} "
                         f"for output {h}x{w} and pad {pad}")
    if resample == "exact":
        return correlate(key, kernels, (h, w), method=method)
    if resample != "original":
        raise ValueError(f"transport_correlation: unknown resample {resample!r}; valid: 'exact', 'original'")
    full = correlate(key, kernels, (h + 1, w + 1), method=method)
    a_u = _resize_weights(h, pad, hk, full.device, full.dtype).view(h, 1)
    a_v = _resize_weights(w, pad, wk, full.device, full.dtype).view(1, w)
    rows = full[..., :h, :] * (1 - a_u) + full[..., 1:, :] * a_u  # [B, R, h, w+1]
    return rows[..., :w] * (1 - a_v) + rows[..., 1:] * a_v
