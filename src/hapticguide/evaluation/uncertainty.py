"""Scores of a predicted distribution of the person's future positions.

A probabilistic prediction gives, per window and future step, a bivariate Gaussian over the
person's position: a mean ``(n, steps, 2)`` and a covariance ``(n, steps, 2, 2)`` (m, m²),
in the frame the positions are compared in. What a planner needs of it (a region that holds
the person with a known probability) is scored here, model-free and per horizon step:

- :func:`gaussian_nll`: negative log-likelihood of the true position (nats; lower is better);
- :func:`coverage`: the share of true positions inside the predicted region of level ``p``,
  the ellipse ``d² ≤ χ²₂(p) = -2 ln(1 - p)`` of the squared Mahalanobis distance ``d²``
  (:func:`mahalanobis2`); a calibrated prediction covers ``p``;
- :func:`miscalibration_area`: the mean gap ``|coverage(p) - p|`` over levels ``p`` (0 when
  calibrated, whatever the sharpness);
- :func:`ellipse_area`: the area of the level-``p`` ellipse (m²; its mean is the sharpness:
  smaller is sharper, and only meaningful beside a coverage); :func:`ellipse_outline`: the
  ellipse as a polygon (what ``hapticguide predict`` draws);
- :func:`min_ade_fde`: the best of ``k`` sampled paths (the minADE/minFDE of the
  trajectory-forecasting literature, ``k = 20`` by convention);
- :func:`conformal_scale`: split-conformal recalibration, a per-step factor on the
  covariance fitted on validation windows so that the level-``p`` region covers ``p`` there;
- :func:`residual_covariance`: the covariance of a point predictor's residuals per step, the
  Gaussian a deterministic model (or the delayed-robot baseline) is given to be compared.

A covariance that is not symmetric positive definite, or not finite, is an error naming how
many there are, never a silent score.
"""

from __future__ import annotations

import math

import numpy as np

from hapticguide.data.predictions import Spread
from hapticguide.geometry import rotate_covariance, wrap_angle

#: the floor of a fitted residual spread: a motion-capture marker's precision, 1 mm
MIN_SD_M = 1e-3
MIN_SD_RAD = 1e-3  #: and of its heading, about 0.06 degrees
MIN_SCALE = 1e-6  #: the smallest conformal factor (see :func:`conformal_scale`)
#: the levels of :func:`miscalibration_area` (1 %, 2 %, ... 99 %)
LEVELS = np.linspace(0.01, 0.99, 99)


def chi2_2(level: float | np.ndarray) -> float | np.ndarray:
    """The ``level`` quantile of χ² with 2 degrees of freedom: ``-2 ln(1 - level)``."""
    level = np.asarray(level, dtype=float)
    if np.any((level <= 0) | (level >= 1)):
        raise ValueError(f"levels must lie in (0, 1), got {level}")
    out = -2.0 * np.log1p(-level)
    return float(out) if out.ndim == 0 else out


def check_covariance(cov: np.ndarray) -> None:
    """Raise ``ValueError`` unless every ``(..., 2, 2)`` matrix is finite, symmetric and
    positive definite."""
    cov = np.asarray(cov, dtype=float)
    if cov.shape[-2:] != (2, 2):
        raise ValueError(f"covariances must be (..., 2, 2), got {cov.shape}")
    a, b, c, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 0], cov[..., 1, 1]
    bad = ~np.isfinite(cov).all(axis=(-2, -1))
    bad |= ~np.isclose(b, c, rtol=1e-9, atol=1e-15)
    bad |= (a <= 0) | (a * d - b * c <= 0)
    if bad.any():
        raise ValueError(f"{int(bad.sum())} of {bad.size} covariances are not finite, "
                         "symmetric and positive definite")


def mahalanobis2(mean: np.ndarray, cov: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance ``(..., )`` of ``true`` from ``mean`` under ``cov``."""
    check_covariance(cov)
    r = np.asarray(true, float) - np.asarray(mean, float)
    a, b, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = a * d - b * b
    return (d * r[..., 0] ** 2 - 2 * b * r[..., 0] * r[..., 1] + a * r[..., 1] ** 2) / det


def gaussian_nll(mean: np.ndarray, cov: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Negative log-likelihood ``(..., )`` of ``true`` under ``N(mean, cov)``, nats."""
    det = cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] ** 2
    return 0.5 * (mahalanobis2(mean, cov, true) + np.log(det)) + math.log(2 * math.pi)


def inside(mean: np.ndarray, cov: np.ndarray, true: np.ndarray, level: float) -> np.ndarray:
    """1.0 where the true position lies in the level-``p`` ellipse, else 0.0
    (``(n, steps)``): what :func:`coverage` averages over windows."""
    return (mahalanobis2(mean, cov, true) <= chi2_2(level)).astype(np.float64)


def ellipse_area(cov: np.ndarray, level: float = 0.9) -> np.ndarray:
    """Area ``(...)`` of each level-``p`` ellipse, m²: ``π χ²₂(p) √det Σ``."""
    check_covariance(cov)
    det = cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] ** 2
    return math.pi * chi2_2(level) * np.sqrt(det)


def coverage(mean: np.ndarray, cov: np.ndarray, true: np.ndarray,
             levels: float | np.ndarray) -> np.ndarray:
    """Share of windows whose true position lies in the level-``p`` region, per step:
    ``(steps,)`` for one level, ``(len(levels), steps)`` for several. Inputs
    ``(n, steps, ...)``."""
    d2 = mahalanobis2(mean, cov, true)
    q = np.atleast_1d(chi2_2(levels))
    out = (d2[None] <= q[:, None, None]).mean(axis=1)
    return out[0] if np.ndim(levels) == 0 else out


def miscalibration_area(mean: np.ndarray, cov: np.ndarray, true: np.ndarray,
                        levels: np.ndarray = LEVELS) -> np.ndarray:
    """Mean ``|coverage(p) - p|`` over ``levels``, per step ``(steps,)``: 0 when the
    regions hold what they claim, up to 0.5 when they never (or always) do."""
    return np.abs(coverage(mean, cov, true, levels) - np.asarray(levels)[:, None]).mean(axis=0)


def ellipse_outline(mean: np.ndarray, cov: np.ndarray, level: float = 0.9,
                    points: int = 36) -> np.ndarray:
    """The level-``p`` ellipse of each Gaussian as a closed polygon ``(..., points + 1, 2)``
    (the first point repeated last): ``mean + L sqrt(χ²₂(p)) (cos θ, sin θ)``, ``L L' = cov``."""
    check_covariance(cov)
    theta = np.linspace(0, 2 * np.pi, points + 1)
    theta[-1] = 0.0  # exactly closed
    circle = np.sqrt(chi2_2(level)) * np.stack([np.cos(theta), np.sin(theta)], -1)
    return np.asarray(mean, float)[..., None, :] + np.einsum(
        "...ij,kj->...ki", np.linalg.cholesky(cov), circle)


def sample_paths(mean: np.ndarray, cov: np.ndarray, k: int,
                 rng: np.random.Generator) -> np.ndarray:
    """``k`` draws ``(k, n, steps, 2)`` of each step's Gaussian (independent steps)."""
    check_covariance(cov)
    chol = np.linalg.cholesky(cov)
    z = rng.standard_normal((k, *mean.shape))
    return mean[None] + np.einsum("...ij,k...j->k...i", chol, z)


def min_ade_fde(samples: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per window ``(n,)``: the smallest mean displacement over the steps (minADE) and the
    smallest final displacement (minFDE) among ``samples`` ``(k, n, steps, 2)``, m; the two
    minima may come from different samples, as in the literature."""
    de = np.linalg.norm(samples - np.asarray(true, float)[None], axis=-1)  # (k, n, steps)
    return de.mean(axis=-1).min(axis=0), de[..., -1].min(axis=0)


def conformal_scale(mean: np.ndarray, cov: np.ndarray, true: np.ndarray,
                    level: float = 0.9) -> np.ndarray:
    """Per-step factors ``(steps,)`` on the covariance, fitted on validation windows: the
    split-conformal quantile of ``d²`` (rank ``⌈(n + 1) p⌉`` of ``n``) over ``χ²₂(p)``, so
    that ``cov * scale[:, None, None]`` puts a share of at least ``p`` of these windows (and,
    exchangeably, of new ones) in the level-``p`` region. Fit it on validation windows only.

    With fewer than :func:`conformal_minimum` windows the rank exceeds ``n`` and the
    guarantee cannot hold; the largest ``d²`` is used then (the prediction files record
    how many windows the factor saw, and the report flags such a fit)."""
    d2 = mahalanobis2(mean, cov, true)  # (n, steps)
    n = d2.shape[0]
    if n == 0:
        raise ValueError("no validation windows to fit a conformal scale on")
    rank = min(n, math.ceil((n + 1) * level))
    # a predictor exact on every validation window would get a factor 0: a singular
    # covariance, which no score takes; the floor keeps it a (vanishing) Gaussian
    return np.maximum(np.sort(d2, axis=0)[rank - 1] / chi2_2(level), MIN_SCALE)


def conformal_minimum(level: float = 0.9) -> int:
    """The fewest windows whose split-conformal quantile at ``level`` is finite."""
    return math.ceil(level / (1 - level) - 1e-9)


def residual_covariance(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Covariance ``(steps, 2, 2)`` of the residuals ``true - pred`` ``(n, steps, 2)`` about
    zero (the point prediction is the mean): the Gaussian given to a deterministic model,
    fitted on its validation windows."""
    r = np.asarray(true, float) - np.asarray(pred, float)
    if r.shape[0] < 3:
        raise ValueError(f"a residual covariance needs at least 3 windows, got {r.shape[0]}")
    return np.einsum("nti,ntj->tij", r, r) / r.shape[0]


# --- the Gaussian of a prediction file ------------------------------------------------


def _relative(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World vectors ``(..., 2)`` in the frame of a robot heading ``yaw`` ``(...)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], -1)


def head_spread(cov: np.ndarray, yaw_sd: np.ndarray, val: tuple[np.ndarray, ...]) -> Spread:
    """The :class:`Spread` of a model's Gaussian head on the test windows (``cov``
    ``(n, steps, 2, 2)``, ``yaw_sd`` ``(n, steps)``, world frame), with its conformal
    factor fitted on the validation windows ``val = (pred, true, cov)``."""
    v_pred, v_true, v_cov = val
    return Spread(cov, yaw_sd, conformal_scale(v_pred[..., :2], v_cov, v_true[..., :2]),
                  "head", len(v_pred))


def residual_spread(val: tuple[np.ndarray, ...], test_yaw: np.ndarray) -> Spread:
    """The Gaussian a point predictor is given: per predicted tick, the covariance of its
    validation residuals in the robot's frame at that tick (where the person's along- and
    cross-track errors differ), and the RMS of its heading residuals; turned into the world
    by each test window's robot heading ``test_yaw`` ``(n, steps)``.

    ``val = (pred, true, robot_yaw)`` of the validation windows (``(n, steps, 3)``,
    ``(n, steps, 3)``, ``(n, steps)``). The conformal factor is fitted on the same windows:
    it corrects what a Gaussian misses of the residuals' shape (heavy tails), with three
    numbers per tick fitted before it."""
    v_pred, v_true, v_yaw = val
    rel = _relative(v_true[..., :2] - v_pred[..., :2], v_yaw)
    # the floor keeps an exact or one-dimensional fit (a method that reproduces synthetic
    # data) positive definite; it is far below any real residual
    cov_rel = residual_covariance(np.zeros_like(rel), rel) + MIN_SD_M ** 2 * np.eye(2)
    yaw_sd = np.sqrt(np.mean(wrap_angle(v_true[..., 2] - v_pred[..., 2]) ** 2, axis=0)
                     + MIN_SD_RAD ** 2)
    scale = conformal_scale(v_pred[..., :2], rotate_covariance(cov_rel[None], v_yaw),
                            v_true[..., :2])
    return Spread(rotate_covariance(cov_rel[None], test_yaw),
                  np.broadcast_to(yaw_sd, test_yaw.shape).copy(), scale, "residuals",
                  len(v_pred))
