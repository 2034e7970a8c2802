"""The Gaussian head of a probabilistic GRU: where the person *may* be at each future tick.

Beside the paper's residual mean of P (x, y, yaw relative to the robot, normalized), a
second linear layer reads the same hidden state of cell 2 and gives, per predicted tick,
``SPREAD = 4`` raw outputs ``s = (log sigma_x, log sigma_y, a, log sigma_yaw)``: a
bivariate Gaussian over (x, y) with correlation ``rho = RHO_MAX * tanh(a)`` and a normal
over the yaw, in the normalized units and robot-relative frame the mean is predicted in.
The head is not fed back (the decoder feeds its mean, as the paper's model does), so the
mean path keeps the paper's form and its MDE/FDE/MAE/FAE stay comparable.

Training minimises :func:`nll`, the negative log-likelihood of the true P per tick (the
x-y term plus the yaw term), averaged like the paper's MSE over windows and ticks.
:func:`physical` turns the head's outputs into metres and radians in the robot's frame;
rotating that covariance into the world is the caller's
(:func:`hapticguide.models.fold_model.predict_world`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

#: raw outputs per predicted tick: log sigma_x, log sigma_y, a (of rho), log sigma_yaw
SPREAD = 4
RHO_MAX = 0.999  #: |rho| stays below 1, so every covariance is positive definite
_LOG_2PI = math.log(2 * math.pi)


def nll(mean: torch.Tensor, spread: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood ``(...)`` of ``target`` under the head's Gaussian; features
    on the last axis: ``mean``/``target (..., 3)`` (x, y, yaw), ``spread (..., 4)``."""
    log_sx, log_sy, a, log_st = spread.unbind(-1)
    rho = RHO_MAX * torch.tanh(a)
    zx = (target[..., 0] - mean[..., 0]) * torch.exp(-log_sx)
    zy = (target[..., 1] - mean[..., 1]) * torch.exp(-log_sy)
    zt = (target[..., 2] - mean[..., 2]) * torch.exp(-log_st)
    one_minus = 1 - rho * rho
    xy = (_LOG_2PI + log_sx + log_sy + 0.5 * torch.log(one_minus)
          + 0.5 * (zx * zx - 2 * rho * zx * zy + zy * zy) / one_minus)
    return xy + 0.5 * _LOG_2PI + log_st + 0.5 * zt * zt


def physical(spread: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(cov (..., 2, 2) [m²], yaw_sd (...) [rad])`` in the robot's frame from the head's
    outputs ``(..., 4)``; ``scale (3,)``: P's normalizer scale (physical per normalized
    unit, :meth:`hapticguide.data.normalize.MinMaxNormalizer.scale`).

    Raises ``ValueError`` for outputs that are not finite: a silent NaN covariance must
    never reach a planner."""
    spread = np.asarray(spread, dtype=np.float64)
    bad = ~np.isfinite(spread).all(axis=-1)
    if bad.any():
        raise ValueError(f"{int(bad.sum())} of {bad.size} predicted spreads are not finite")
    sx = np.exp(spread[..., 0]) * scale[0]
    sy = np.exp(spread[..., 1]) * scale[1]
    rho = RHO_MAX * np.tanh(spread[..., 2])
    cov = np.empty((*spread.shape[:-1], 2, 2))
    cov[..., 0, 0], cov[..., 1, 1] = sx * sx, sy * sy
    cov[..., 0, 1] = cov[..., 1, 0] = rho * sx * sy
    return cov, np.exp(spread[..., 3]) * scale[2]
