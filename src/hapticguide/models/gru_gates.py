"""The GRU cell's elementwise gate math, fused into one compiled loop per cell step (CPU).

Why: in :mod:`hapticguide.models.stacked_gru` a cell step is one batched matmul per
projection plus the gate math. Written as PyTorch operators, that math is 5 operators
forward and 11 backward per cell and step, each a pass over a small block with its own
dispatch cost (20-30 us each: half of a training step's time on this CPU). Here it is one
pass over the block that reads each input once, with the hand-derived gradient, split
over the models on the same threads as PyTorch.

Activations: ``tanh`` is Eigen's rational approximation (an odd degree-13 numerator over
an even degree-6 denominator on the input clamped to +-7.9, max error 3e-7) and
``sigmoid(x) = (1 + tanh(x / 2)) / 2`` (max error 2e-7); both are plain arithmetic, so
the compiler vectorizes the loops, where ``math.exp`` is a scalar library call and
measured 10x slower. These errors are below float32 training noise;
``tests/test_stacked_training.py`` checks the stack against ``nn.GRUCell`` training.

Layout (:mod:`hapticguide.models.stacked_gru`): one step's C-contiguous
``(models, features, batch)`` blocks, gate order r, z, n along the feature axis (PyTorch's).
"""

from __future__ import annotations

import numba
import numpy as np
import torch

F32 = np.float32
# error_model "numpy": no zero-division check, which would stop the loops vectorizing
JIT = {"fastmath": True, "error_model": "numpy", "cache": True}


def use_torch_threads() -> None:
    """Run the kernels on as many threads as PyTorch's operators (``train.threads``).

    The first call launches numba's OpenMP layer, which resets the process's OpenMP thread
    count to ``NUMBA_NUM_THREADS``, PyTorch's included; so PyTorch's count is set back."""
    threads = torch.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    torch.set_num_threads(threads)


@numba.njit(inline="always", **JIT)
def tanh(x: float) -> float:  # pragma: no cover - compiled
    c = F32(7.90531110763549805)  # beyond it the approximation rounds to +-1
    x = min(max(x, -c), c)
    x2 = x * x
    p = F32(-2.76076847742355e-16)
    p = p * x2 + F32(2.00018790482477e-13)
    p = p * x2 + F32(-8.60467152213735e-11)
    p = p * x2 + F32(5.12229709037114e-08)
    p = p * x2 + F32(1.48572235717979e-05)
    p = p * x2 + F32(6.37261928875436e-04)
    p = p * x2 + F32(4.89352455891786e-03)
    q = F32(1.19825839466702e-06)
    q = q * x2 + F32(1.18534705686654e-04)
    q = q * x2 + F32(2.26843463243900e-03)
    q = q * x2 + F32(4.89352518554385e-03)
    return p * x / q


@numba.njit(inline="always", **JIT)
def sigmoid(x: float) -> float:  # pragma: no cover - compiled
    return F32(0.5) * tanh(F32(0.5) * x) + F32(0.5)


@numba.njit(parallel=True, **JIT)
def cell_forward(gi: np.ndarray, bi: np.ndarray, gh: np.ndarray, bh: np.ndarray,
                 h: np.ndarray, out: np.ndarray, rz: np.ndarray, n: np.ndarray,
                 ghn: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out = (1 - z) n + z h`` with ``r, z = sigmoid(gi + bi + gh + bh)`` and
    ``n = tanh(gi_n + bi_n + r (gh_n + bh_n))``.

    ``gi``/``gh``: the input and hidden projections ``(M, 3H, B)`` without bias; ``bi``/``bh``
    their biases ``(M, 3H)``. Keeps what the backward needs: the gates ``rz (M, 2H, B)``,
    the candidate ``n`` and its hidden term ``ghn = gh_n + bh_n`` (both ``(M, H, B)``).
    """
    m, hid, b = h.shape
    for i in numba.prange(m):
        for j in range(hid):
            br = bi[i, j] + bh[i, j]
            bz = bi[i, hid + j] + bh[i, hid + j]
            bn, bhn = bi[i, 2 * hid + j], bh[i, 2 * hid + j]
            for k in range(b):
                r = sigmoid(gi[i, j, k] + gh[i, j, k] + br)
                z = sigmoid(gi[i, hid + j, k] + gh[i, hid + j, k] + bz)
                hn = gh[i, 2 * hid + j, k] + bhn
                c = tanh(gi[i, 2 * hid + j, k] + bn + r * hn)
                rz[i, j, k] = r
                rz[i, hid + j, k] = z
                n[i, j, k] = c
                ghn[i, j, k] = hn
                out[i, j, k] = c + z * (h[i, j, k] - c)


@numba.njit(parallel=True, **JIT)
def cell_backward(dh: np.ndarray, h: np.ndarray, rz: np.ndarray, n: np.ndarray,
                  ghn: np.ndarray, dgi: np.ndarray, dgh: np.ndarray, t: int,
                  carry: np.ndarray) -> None:  # pragma: no cover - compiled
    """Given ``dh = dL/dh'`` and the step's input ``h`` and tape (:func:`cell_forward`): the
    pre-activation gradients of the input projection (``dgi[:, :, t]``) and of the hidden
    projection (``dgh[:, :, t]``), both ``(M, 3H, T, B)``: written model-major, the layout of
    the weight-gradient products, at the step's place; and ``carry = dh z``, the direct
    path to ``h`` (its path through the hidden projection is the caller's matmul)."""
    m, hid, b = dh.shape
    one = F32(1.0)
    for i in numba.prange(m):
        for j in range(hid):
            for k in range(b):
                g = dh[i, j, k]
                r = rz[i, j, k]
                z = rz[i, hid + j, k]
                c = n[i, j, k]
                dnp = g * (one - z) * (one - c * c)  # through tanh
                dz = g * (h[i, j, k] - c) * z * (one - z)
                dr = dnp * ghn[i, j, k] * r * (one - r)
                dgi[i, j, t, k] = dr
                dgi[i, hid + j, t, k] = dz
                dgi[i, 2 * hid + j, t, k] = dnp
                dgh[i, j, t, k] = dr
                dgh[i, hid + j, t, k] = dz
                dgh[i, 2 * hid + j, t, k] = dnp * r
                carry[i, j, k] = g * z
