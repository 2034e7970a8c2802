"""Compiled depth work of the live node: downsampling a frame and the VAE's encoder.

Why this exists: ``hapticguide serve`` downsamples each depth image as it arrives and
encodes it with the fold's VAE, and when the image is the last sample a tick waited for,
both lie between that sample and the tick's prediction. On one frame the library paths
spend more on calls than on arithmetic: :func:`~hapticguide.data.ingest.depth.downsample`
(three OpenCV calls and the batch bookkeeping of its ``Downsampler``) about 0.3 ms on this
machine, eager PyTorch's encoder about 0.7 ms in a dozen operator calls. Every one of
those calls also releases the GIL, and a node that shares its interpreter with another
busy thread (the player in ``bench/bench_serve.py``) may then wait milliseconds to get it
back. Here each is one numba-compiled loop nest that keeps the GIL: 0.08 ms and 0.25 ms.

* :func:`downsample_frame` gives :func:`~hapticguide.data.ingest.depth.downsample`'s frame
  bit for bit (the sync stage's, so ``serve`` still answers exactly as ``predict``): where
  the output tiles a native uint16 frame in whole blocks of at most 256 pixels, integer
  block sums and valid counts are exact, and so is what OpenCV's area means make of them
  (an exact float32 sum times ``1.f / area``); the division and rounding are the
  ``Downsampler``'s, in float32, compiled without ``fastmath``. Any other frame (a float
  32FC1 image, big-endian pixels, a size that does not tile) goes to ``downsample``.
* :class:`EncoderKernel` is :meth:`DepthVAE.encode`'s mean ``mu`` of one frame, scaling
  included (:func:`~hapticguide.models.vae.scale_depth`), with ``fastmath`` like
  :mod:`hapticguide.models.gru_kernel`: it equals the PyTorch encoder to float32 rounding,
  not bit for bit (``tests/test_predictor.py``); the VAE stage's latents stay PyTorch's.

The first call compiles (seconds); the machine code is cached beside this file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch

from hapticguide.data.ingest.depth import MIN_VALID, downsample
from hapticguide.models.vae import MIN_VALID as MIN_SCALED
from hapticguide.models.vae import DepthVAE

#: largest block whose sum of uint16 pixels float32 holds exactly (256 * 65535 < 2**24)
MAX_EXACT_AREA = 256
KERNEL = 4  # the VAE's convolutions: 4x4, stride 2, padding 1


def _conv_size(n: int) -> int:
    """Output size of one of the VAE's convolutions (``DepthVAE``'s geometry)."""
    return (n + 2 - KERNEL) // 2 + 1


@numba.njit(cache=True)
def _block_means(mm: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out`` (h_out, w_out) uint16: the mean of the valid (> 0) pixels of each block of
    ``mm`` (h, w) uint16, 0 where fewer than ``MIN_VALID`` of them are valid."""
    h_out, w_out = out.shape
    bh, bw = mm.shape[0] // h_out, mm.shape[1] // w_out
    inv = np.float32(1) / np.float32(bh * bw)
    col_sum = np.empty(mm.shape[1], np.int32)
    col_valid = np.empty(mm.shape[1], np.int32)
    for by in range(h_out):
        col_sum[:] = 0
        col_valid[:] = 0
        for y in range(by * bh, (by + 1) * bh):
            row = mm[y]
            for x in range(mm.shape[1]):
                v = np.int32(row[x])
                col_sum[x] += v
                col_valid[x] += np.int32(v > 0)
        for bx in range(w_out):
            total, valid = 0, 0
            for x in range(bx * bw, (bx + 1) * bw):
                total += col_sum[x]
                valid += col_valid[x]
            share = np.float32(valid) * inv
            if share >= np.float32(MIN_VALID):
                mean = np.rint((np.float32(total) * inv) / share)
                out[by, bx] = np.uint16(min(max(mean, np.float32(0)), np.float32(65535)))
            else:
                out[by, bx] = 0


def downsample_frame(mm: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``downsample(mm, size)``: one (H, W) frame of mm -> ``size`` = (width, height)
    uint16 mm, compiled where that is exact (module docstring)."""
    w_out, h_out = size
    h, w = mm.shape
    if (mm.dtype != np.uint16 or h % h_out or w % w_out
            or (h // h_out) * (w // w_out) > MAX_EXACT_AREA):
        return downsample(mm, size)
    out = np.empty((h_out, w_out), np.uint16)
    _block_means(mm, out)
    return out


@numba.njit(cache=True)
def _scale(frame: np.ndarray, max_depth_mm: np.float32,
           padded: np.ndarray) -> None:  # pragma: no cover - compiled
    """``scale_depth`` of ``frame`` (H, W) uint16 into the interior of ``padded``
    (H + 2, W + 2, 1), whose border stays 0 (the convolution's zero padding)."""
    lo, one = np.float32(MIN_SCALED), np.float32(1)
    for y in range(frame.shape[0]):
        for x in range(frame.shape[1]):
            mm = np.float32(frame[y, x])
            v = np.float32(0)
            if mm > 0:
                v = min(max(one - mm / max_depth_mm, lo), one)
            padded[y + 1, x + 1, 0] = v


@numba.njit(cache=True, fastmath=True)
def _conv_relu(x: np.ndarray, w: np.ndarray, b: np.ndarray, col: np.ndarray,
               out: np.ndarray) -> None:  # pragma: no cover - compiled
    """ReLU of a 4x4, stride-2 convolution of ``x`` (H + 2, W + 2, C) zero-padded, into
    the interior of ``out`` (H / 2 + 2, W / 2 + 2, O); ``w`` (O, 4 * 4 * C) in (row,
    column, channel) order; ``col`` (4 * 4 * C,) scratch."""
    channels = x.shape[2]
    for y in range(out.shape[0] - 2):
        for xo in range(out.shape[1] - 2):
            k = 0
            for i in range(KERNEL):
                for j in range(KERNEL):
                    for c in range(channels):
                        col[k] = x[2 * y + i, 2 * xo + j, c]
                        k += 1
            for o in range(out.shape[2]):
                a = b[o]
                for k in range(col.shape[0]):
                    a += w[o, k] * col[k]
                out[y + 1, xo + 1, o] = max(a, np.float32(0))


@numba.njit(cache=True, fastmath=True)
def _linear(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:  # pragma: no cover
    """``w @ interior(x) + b``: ``x`` (H + 2, W + 2, C) padded, ``w`` (L, H, W, C)."""
    z = b.copy()
    for j in range(w.shape[0]):
        a = np.float32(0)
        for y in range(w.shape[1]):
            for xo in range(w.shape[2]):
                for c in range(w.shape[3]):
                    a += w[j, y, xo, c] * x[y + 1, xo + 1, c]
        z[j] += a
    return z


@dataclass(frozen=True)
class EncoderKernel:
    """Float32 copies of a :class:`DepthVAE` encoder's weights, the compiled encoder, and
    its zero-padded activations (kept: one frame at a time, no allocation per frame)."""

    frame_shape: tuple[int, int]  # (height, width) of the VAE's input
    max_depth_mm: np.float32
    convs: tuple[tuple[np.ndarray, np.ndarray], ...]  # (w (O, 16 C), b (O,)) per layer
    mu: tuple[np.ndarray, np.ndarray]  # fc_mu: w (L, H, W, C) over the last activation, b
    padded: tuple[np.ndarray, ...]  # (H + 2, W + 2, C) before each layer and after the last
    cols: tuple[np.ndarray, ...]  # per layer, one output pixel's inputs

    @classmethod
    def from_model(cls, vae: DepthVAE) -> EncoderKernel:
        def f32(t: torch.Tensor) -> np.ndarray:
            return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32)

        layers = [m for m in vae.encoder if isinstance(m, torch.nn.Conv2d)]
        convs = tuple((f32(c.weight.permute(0, 2, 3, 1).reshape(c.out_channels, -1)),
                       f32(c.bias)) for c in layers)
        sizes = [(vae.height, vae.width)]  # before each convolution and after the last
        for _ in layers:
            sizes.append((_conv_size(sizes[-1][0]), _conv_size(sizes[-1][1])))
        channels = (1, *vae.channels)
        padded = tuple(np.zeros((h + 2, w + 2, c), np.float32)
                       for (h, w), c in zip(sizes, channels, strict=True))
        h, w = sizes[-1]
        mu_w = vae.fc_mu.weight.reshape(vae.latent_dim, channels[-1], h, w).permute(0, 2, 3, 1)
        return cls(sizes[0], np.float32(vae.max_depth_mm), convs, (f32(mu_w), f32(vae.fc_mu.bias)),
                   padded, tuple(np.empty(w.shape[1], np.float32) for w, _ in convs))

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        """The latent mean ``(latent_dim,)`` float32 of one uint16 mm frame ``(H, W)``."""
        if frame.shape != self.frame_shape:
            raise ValueError(f"encoder expects a frame of {self.frame_shape}; got "
                             f"{frame.shape}")
        _scale(np.ascontiguousarray(frame, dtype=np.uint16), self.max_depth_mm,
               self.padded[0])
        for (w, b), col, x, out in zip(self.convs, self.cols, self.padded[:-1],
                                       self.padded[1:], strict=True):
            _conv_relu(x, w, b, col, out)
        return _linear(self.padded[-1], *self.mu)
