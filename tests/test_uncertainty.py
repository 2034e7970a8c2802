"""Scores of predicted distributions, on cases computed by hand and on draws of a known
Gaussian (where a calibrated prediction must score as calibrated)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hapticguide.evaluation import uncertainty as u


def iso(n: int, steps: int, sigma: float) -> np.ndarray:
    return np.broadcast_to(sigma ** 2 * np.eye(2), (n, steps, 2, 2)).copy()


def correlated(n: int, steps: int) -> np.ndarray:
    """A correlated covariance that grows with the step, as a forecast's does."""
    s = np.linspace(0.02, 0.06, steps)
    cov = np.zeros((n, steps, 2, 2))
    cov[..., 0, 0], cov[..., 1, 1] = s ** 2, (0.5 * s) ** 2
    cov[..., 0, 1] = cov[..., 1, 0] = 0.6 * s * 0.5 * s
    return cov


def test_isotropic_gaussian_by_hand() -> None:
    mean = np.zeros((1, 1, 2))
    true = np.array([[[0.3, 0.4]]])  # 0.5 m away
    cov = iso(1, 1, 0.25)
    assert u.mahalanobis2(mean, cov, true)[0, 0] == pytest.approx(0.25 / 0.0625)
    assert u.gaussian_nll(mean, cov, true)[0, 0] == pytest.approx(
        0.25 / (2 * 0.0625) + math.log(2 * math.pi * 0.0625))
    assert u.ellipse_area(cov, 0.9)[0, 0] == pytest.approx(math.pi * -2 * math.log(0.1) * 0.0625)
    assert u.chi2_2(0.5) == pytest.approx(2 * math.log(2))


def test_ellipse_outline_lies_on_the_level_set() -> None:
    """Every point of the outline is at exactly the level's Mahalanobis distance, the
    polygon is closed, and its area approaches the ellipse's."""
    cov = np.array([[[0.04, 0.015], [0.015, 0.01]]])
    mean = np.array([[1.0, -2.0]])
    ring = u.ellipse_outline(mean, cov, 0.9, points=400)
    assert ring.shape == (1, 401, 2)
    np.testing.assert_array_equal(ring[0, 0], ring[0, -1])
    d2 = u.mahalanobis2(mean[:, None], cov[:, None], ring)
    np.testing.assert_allclose(d2, u.chi2_2(0.9), rtol=1e-9)
    x, y = (ring[0] - mean[0]).T
    shoelace = 0.5 * abs(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))
    assert shoelace == pytest.approx(u.ellipse_area(cov, 0.9)[0], rel=1e-3)


def test_correlation_changes_the_distance() -> None:
    cov = np.array([[[[1.0, 0.8], [0.8, 1.0]]]])
    mean = np.zeros((1, 1, 2))
    along, across = np.array([[[1.0, 1.0]]]), np.array([[[1.0, -1.0]]])
    # along the correlation the person is likelier: d² = 2 / 1.8 against 2 / 0.2
    assert u.mahalanobis2(mean, cov, along)[0, 0] == pytest.approx(2 / 1.8)
    assert u.mahalanobis2(mean, cov, across)[0, 0] == pytest.approx(2 / 0.2)


def test_draws_of_the_predicted_gaussian_score_as_calibrated() -> None:
    rng = np.random.default_rng(0)
    n, steps = 20_000, 4
    mean, cov = rng.normal(size=(n, steps, 2)), correlated(n, steps)
    true = u.sample_paths(mean, cov, 1, rng)[0]
    np.testing.assert_allclose(u.coverage(mean, cov, true, [0.5, 0.9, 0.95]),
                               np.array([[0.5], [0.9], [0.95]]).repeat(steps, 1), atol=0.012)
    assert (u.miscalibration_area(mean, cov, true) < 0.01).all()
    # the same regions four times too small in area (2x in radius) are overconfident
    small = u.coverage(mean, cov / 4, true, 0.9)
    np.testing.assert_allclose(small, 1 - np.exp(-u.chi2_2(0.9) / 8), atol=0.012)
    assert (u.miscalibration_area(mean, cov / 4, true) > 0.2).all()
    # the NLL is lowest at the true covariance
    nll = {f: u.gaussian_nll(mean, cov * f, true).mean() for f in (0.5, 1.0, 2.0)}
    assert nll[1.0] < nll[0.5] and nll[1.0] < nll[2.0]


def test_conformal_scale_restores_coverage_on_new_windows() -> None:
    rng = np.random.default_rng(1)
    n, steps = 4000, 3
    cov = correlated(n, steps)
    mean = np.zeros((n, steps, 2))
    val, test = (u.sample_paths(mean, cov, 1, rng)[0] for _ in range(2))
    claimed = cov / 4  # an overconfident model
    scale = u.conformal_scale(mean, claimed, val, 0.9)  # fitted on validation only
    np.testing.assert_allclose(scale, 4.0, rtol=0.1)
    fixed = claimed * scale[:, None, None]
    assert (u.coverage(mean, fixed, val, 0.9) >= 0.9).all()
    np.testing.assert_allclose(u.coverage(mean, fixed, test, 0.9), 0.9, atol=0.02)
    # too few windows for the guarantee (rank ⌈(n + 1) p⌉ > n below 9 at 0.9): the
    # largest d² is the quantile
    assert u.conformal_minimum(0.9) == 9 and u.conformal_minimum(0.95) == 19
    d2 = u.mahalanobis2(mean[:8], claimed[:8], val[:8])
    np.testing.assert_allclose(u.conformal_scale(mean[:8], claimed[:8], val[:8], 0.9),
                               d2.max(axis=0) / u.chi2_2(0.9))
    with pytest.raises(ValueError, match="no validation windows"):
        u.conformal_scale(mean[:0], claimed[:0], val[:0], 0.9)


def test_residual_covariance_of_a_point_predictor() -> None:
    rng = np.random.default_rng(2)
    n, steps = 50_000, 2
    cov = correlated(n, steps)
    pred = rng.normal(size=(n, steps, 2))
    true = u.sample_paths(pred, cov, 1, rng)[0]
    np.testing.assert_allclose(u.residual_covariance(pred, true), cov[0], rtol=0.03, atol=1e-6)
    with pytest.raises(ValueError, match="at least 3"):
        u.residual_covariance(pred[:2], true[:2])


def test_min_ade_fde_take_the_best_sample() -> None:
    true = np.zeros((1, 3, 2))
    late = np.array([[[0.0, 0.0], [0.0, 0.0], [1.5, 2.0]]])  # displacements 0, 0, 2.5 m
    steady = np.full((1, 3, 2), [0.6, 0.8])  # 1 m at every step
    ade, fde = u.min_ade_fde(np.stack([late, steady, np.zeros((1, 3, 2))]), true)
    assert ade[0] == 0.0 and fde[0] == 0.0
    ade, fde = u.min_ade_fde(np.stack([late, steady]), true)  # minima of different samples
    assert ade[0] == pytest.approx(2.5 / 3) and fde[0] == pytest.approx(1.0)


@pytest.mark.parametrize("bad", [np.array([[1.0, 0.0], [0.0, -1.0]]),  # not positive
                                 np.array([[1.0, 2.0], [2.0, 1.0]]),  # indefinite
                                 np.array([[1.0, 0.1], [0.0, 1.0]]),  # not symmetric
                                 np.array([[np.nan, 0.0], [0.0, 1.0]])])
def test_a_bad_covariance_is_an_error(bad: np.ndarray) -> None:
    cov = iso(3, 2, 0.1)
    cov[1, 1] = bad
    with pytest.raises(ValueError, match="1 of 6 covariances"):
        u.gaussian_nll(np.zeros((3, 2, 2)), cov, np.zeros((3, 2, 2)))


def test_residual_spread_lives_in_the_robot_frame() -> None:
    """Residuals along the robot's heading (SD 10 cm) and across it (SD 1 cm), the robot
    facing every direction: the fitted Gaussian has that shape in the robot's frame and
    turns with each test window's robot heading; Gaussian residuals need no conformal
    correction."""
    rng = np.random.default_rng(5)
    n, steps = 6000, 3
    yaw = rng.uniform(-np.pi, np.pi, (n, steps))
    along, across = 0.1 * rng.standard_normal((n, steps)), 0.01 * rng.standard_normal((n, steps))
    pred = np.zeros((n, steps, 3))
    true = np.stack([np.cos(yaw) * along - np.sin(yaw) * across,
                     np.sin(yaw) * along + np.cos(yaw) * across,
                     0.05 * rng.standard_normal((n, steps))], axis=-1)
    s = u.residual_spread((pred, true, yaw), np.array([[0.0, np.pi / 2, np.pi / 4]]))
    assert (s.source, s.conformal_windows, s.cov.shape) == ("residuals", n, (1, steps, 2, 2))
    floor = u.MIN_SD_M ** 2
    np.testing.assert_allclose(np.diag(s.cov[0, 0]), [0.01 + floor, 1e-4 + floor], rtol=0.06)
    np.testing.assert_allclose(np.diag(s.cov[0, 1]), [1e-4 + floor, 0.01 + floor], rtol=0.06)
    diagonal = s.cov[0, 2]  # 45°: the long axis along x = y
    assert diagonal[0, 1] == pytest.approx((0.01 - 1e-4) / 2, rel=0.06)
    np.testing.assert_allclose(s.yaw_sd, 0.05, rtol=0.03)
    np.testing.assert_allclose(s.conformal, 1.0, atol=0.08)


def test_a_spread_survives_its_prediction_file(tmp_path) -> None:
    """The covariances, heading SDs, conformal factors and their window count are written
    and read back exactly; a file without a spread stays as it was (no new columns)."""
    from hapticguide.data.predictions import (
        Predictions,
        Spread,
        read_predictions,
        write_predictions,
    )

    rng = np.random.default_rng(2)
    n, steps = 5, 4
    a = rng.standard_normal((n, steps, 2, 2))
    spread = Spread(a @ np.swapaxes(a, -1, -2) + np.eye(2), rng.uniform(0.1, 1, (n, steps)),
                    rng.uniform(0.5, 2, steps), "head", 17)
    base = dict(protocol="seen", fold=1, method="gauss_R",
                participant=np.array(["p01"] * n), session=np.array(["s001"] * n),
                start_t_ns=np.arange(n, dtype=np.int64),
                t_ns=np.arange(n * steps, dtype=np.int64).reshape(n, steps),
                pred=rng.standard_normal((n, steps, 3)), true=rng.standard_normal((n, steps, 3)),
                seed=2)
    back = read_predictions(write_predictions(Predictions(**base, spread=spread), tmp_path))
    for k in ("cov", "yaw_sd", "conformal"):
        np.testing.assert_array_equal(getattr(back.spread, k), getattr(spread, k))
    assert (back.spread.source, back.spread.conformal_windows) == ("head", 17)
    np.testing.assert_array_equal(back.spread.calibrated(),
                                  spread.cov * spread.conformal[None, :, None, None])
    plain = read_predictions(write_predictions(Predictions(**{**base, "method": "R"}),
                                               tmp_path))
    assert plain.spread is None
    with pytest.raises(ValueError, match="spread source 'guess'"):
        Spread(spread.cov, spread.yaw_sd, spread.conformal, "guess", 17)
