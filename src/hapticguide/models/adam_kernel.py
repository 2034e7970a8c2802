"""Each model's gradient-norm clip and Adam update of a stack, fused into one loop (CPU).

Why: as PyTorch operators the update is a dozen passes over the stack's flat
``(M, parameters)`` gradient and moments, each with its own dispatch; on the CPU this one
compiled loop per model reads the gradient twice (norm, then update) and each moment once.
The arithmetic is ``torch.optim.Adam``'s (no weight decay, no amsgrad) after
``clip_grad_norm_``, per model; :class:`hapticguide.models.stacked_training.Stack` runs
the same update as PyTorch operators on CUDA, and ``tests/test_stacked_training.py``
checks the stack against ``torch.optim.Adam`` training.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from hapticguide.models.gru_gates import JIT


def clip_adam_step(g: torch.Tensor, m: torch.Tensor, v: torch.Tensor, clip: float,
                   clip_eps: float, b1_weight: torch.Tensor, b2: float, b2_keep: torch.Tensor,
                   bc2_sqrt: torch.Tensor, step_size: torch.Tensor, eps: float,
                   update: torch.Tensor) -> None:
    """:func:`clip_adam` on tensors: the compiled loop on the CPU, :func:`clip_adam_torch`
    on CUDA. ``g``, ``m``, ``v``, ``update``: ``(M, parameters)``; the others ``(M,)``, all
    of ``g``'s dtype. ``g`` may be overwritten."""
    if g.device.type != "cpu":
        clip_adam_torch(g, m, v, clip, clip_eps, b1_weight, b2, b2_keep, bc2_sqrt, step_size,
                        eps, update)
        return
    clip_adam(*(a.numpy() for a in (g, m, v)), clip, clip_eps, b1_weight.numpy(), b2,
              b2_keep.numpy(), bc2_sqrt.numpy(), step_size.numpy(), eps, update.numpy())


def clip_adam_torch(g: torch.Tensor, m: torch.Tensor, v: torch.Tensor, clip: float,
                    clip_eps: float, b1_weight: torch.Tensor, b2: float,
                    b2_keep: torch.Tensor, bc2_sqrt: torch.Tensor, step_size: torch.Tensor,
                    eps: float, update: torch.Tensor) -> None:
    """:func:`clip_adam` as PyTorch operators (CUDA); overwrites ``g`` with the clipped
    gradient."""
    coef = (clip / (g.square().sum(dim=1).sqrt() + clip_eps)).clamp(max=1.0)
    g.mul_(coef[:, None])
    m.lerp_(g, b1_weight[:, None])
    v.mul_(b2_keep[:, None]).addcmul_(g, g, value=1 - b2)
    torch.div(m, (v.sqrt() / bc2_sqrt[:, None]).add_(eps), out=update).mul_(step_size[:, None])


@numba.njit(parallel=True, **JIT)
def clip_adam(g: np.ndarray, m: np.ndarray, v: np.ndarray, clip: float, clip_eps: float,
              b1_weight: np.ndarray, b2: float, b2_keep: np.ndarray, bc2_sqrt: np.ndarray,
              step_size: np.ndarray, eps: float, update: np.ndarray
              ) -> None:  # pragma: no cover - compiled
    """Per model ``i`` (row): clip ``g[i]`` to norm ``clip``, update the moments in place
    (``m = lerp(m, g, b1_weight)``, ``v = v * b2_keep + (1 - b2) g^2``) and write the step
    ``m / (sqrt(v) / bc2_sqrt + eps) * step_size`` to ``update[i]``.

    A model sitting out a step has ``b1_weight = 0``, ``b2_keep = 1``, ``step_size = 0``
    and a zero gradient, so its moments and weights do not move."""
    n_models, width = g.shape
    for i in numba.prange(n_models):
        sq = np.float32(0.0)
        for p in range(width):
            sq += g[i, p] * g[i, p]
        coef = min(np.float32(clip) / (np.float32(math.sqrt(sq)) + np.float32(clip_eps)),
                   np.float32(1.0))
        w1, keep, bc2, size = b1_weight[i], b2_keep[i], bc2_sqrt[i], step_size[i]
        for p in range(width):
            gp = g[i, p] * coef
            mp = m[i, p] + w1 * (gp - m[i, p])
            vp = v[i, p] * keep + np.float32(1.0 - b2) * gp * gp
            m[i, p] = mp
            v[i, p] = vp
            update[i, p] = mp / (math.sqrt(vp) / bc2 + np.float32(eps)) * size
