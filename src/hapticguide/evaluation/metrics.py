"""Trajectory error metrics of the paper (§IV-B), vectorised over windows.

All functions take predicted and true future poses shaped ``(windows, steps, 3)`` with
``(x, y, yaw)`` in metres/radians and return errors per window and step, so the report can
aggregate per horizon, per fold or per window (for paired tests) from the same numbers.

Adding a metric is one :class:`Metric` in :data:`METRICS` (or, for a new kind of error,
one :class:`StepError` in :data:`STEP_ERRORS` too): the ``evaluate`` stage logs it on every
fold run and parent, the report's tables, ``metrics.json`` and ablation show it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from hapticguide.evaluation import uncertainty
from hapticguide.geometry import wrap_angle

if TYPE_CHECKING:
    from hapticguide.data.predictions import Spread


def displacement_errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Euclidean position error per window and step, metres."""
    return np.hypot(pred[..., 0] - true[..., 0], pred[..., 1] - true[..., 1])


def angle_errors_deg(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Absolute heading error per window and step, degrees, wrapped to [0, 180]."""
    return np.degrees(np.abs(wrap_angle(pred[..., 2] - true[..., 2])))


# --- the registry: one declaration per step error and per metric ----------------------


@dataclass(frozen=True)
class StepError:
    """An error of every window at every predicted step: what the horizon curves show
    (``plots/horizon_<protocol>.csv`` column and MLflow curve ``test_<key>``) and what the
    metrics reduce."""

    key: str  # column and curve name, unit included: "DE_m"
    unit: str
    of: Callable[[np.ndarray, np.ndarray], np.ndarray]  # (pred, true) -> (windows, steps)


@dataclass(frozen=True)
class Metric:
    """One number per window and per file: a :class:`StepError` reduced over the predicted
    steps (their mean, or the last step's). Tables, ``metrics.json``, the MLflow fold runs
    (``test_<name>``) and parents (``test_<name>_mean`` / ``_std``) and the ablation read
    these declarations, in this order."""

    name: str
    description: str
    error: StepError | SpreadError
    final_step: bool  # the last predicted step only (FDE, FAE), else all steps
    decimals: int  # shown in the markdown tables
    in_paper: bool  # the paper's Tables I and II report it
    verdict: bool = False  # the ablation's verdicts (better / worse) are decided on it

    @property
    def unit(self) -> str:
        return self.error.unit

    def per_window(self, errors: np.ndarray) -> np.ndarray:
        """``(windows,)`` from this metric's step errors ``(windows, steps)``."""
        return errors[:, -1] if self.final_step else errors.mean(axis=1)

    def value(self, errors: np.ndarray) -> float:
        """The metric of a set of windows (the mean of :meth:`per_window`, computed over
        all steps at once for a mean metric)."""
        return float(errors[:, -1].mean() if self.final_step else errors.mean())


DE = StepError("DE_m", "m", displacement_errors)
AE = StepError("AE_deg", "deg", angle_errors_deg)
STEP_ERRORS = (DE, AE)
METRICS = (
    Metric("MDE", "mean displacement error over the predicted steps", DE, False, 4, True,
           verdict=True),
    Metric("FDE", "displacement error at the last predicted step", DE, True, 4, True),
    Metric("MAE", "mean heading error over the predicted steps", AE, False, 3, True),
    Metric("FAE", "heading error at the last predicted step", AE, True, 3, True),
)
METRIC_NAMES = tuple(m.name for m in METRICS)
VERDICT_METRIC = next(m for m in METRICS if m.verdict)


# --- the scores of a predicted Gaussian (prediction files with a spread) -----------------


@dataclass(frozen=True)
class SpreadError:
    """A score of every window's predicted Gaussian over the position at every predicted
    step, on a file with a spread: of its covariances as predicted and of its recalibrated
    ones (``<key>_cal``, :data:`CALIBRATED`). Metrics reduce it as they do a
    :class:`StepError`."""

    key: str
    unit: str
    of: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]  # (mean, cov, true)


def _inside(level: float) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    return lambda mean, cov, true: uncertainty.inside(mean, cov, true, level)


NLL_E = SpreadError("NLL_nats", "nats", uncertainty.gaussian_nll)
INSIDE = {p: SpreadError(f"in{round(100 * p)}", "share", _inside(p)) for p in (0.5, 0.9, 0.95)}
AREA = SpreadError("area90_m2", "m²", lambda mean, cov, true: uncertainty.ellipse_area(cov))
SPREAD_ERRORS = (NLL_E, *INSIDE.values(), AREA)
SPREAD_METRICS = (
    Metric("NLL", "mean negative log-likelihood of the true position under the predicted "
           "Gaussian", NLL_E, False, 3, False, verdict=True),
    *(Metric(f"COV{round(100 * p)}", f"share of true positions inside the predicted "
             f"{100 * p:g} % ellipse (calibrated: {p:g})", e, False, 3, False)
      for p, e in INSIDE.items()),
    Metric("AREA90", "mean area of the predicted 90 % ellipse (sharpness; smaller is "
           "sharper, meaningful beside COV90)", AREA, False, 4, False),
)
SPREAD_METRIC_NAMES = tuple(m.name for m in SPREAD_METRICS)
SPREAD_VERDICT_METRIC = next(m for m in SPREAD_METRICS if m.verdict)
CALIBRATED = "_cal"  #: suffix of a score of the recalibrated covariances
SAMPLES = 20  #: sampled paths of minADE/minFDE (the literature's best of 20)
#: whole-file scores of a spread: best of :data:`SAMPLES` sampled paths (independent
#: steps), and the miscalibration area over 1-99 % (raw and recalibrated)
FILE_SCORES = ("minADE20", "minFDE20", "MISCAL", f"MISCAL{CALIBRATED}")


def recalibrated(metric: Metric, suffix: str = CALIBRATED) -> Metric:
    """``metric`` scored on recalibrated covariances: name and key with ``suffix``
    (:data:`CALIBRATED`, as :func:`spread_scores` names them, or another recalibration's)."""
    e = metric.error
    return replace(metric, name=metric.name + suffix,
                   error=SpreadError(e.key + suffix, e.unit, e.of))


def spread_errors(pred: np.ndarray, true: np.ndarray, cov: np.ndarray) -> dict[str, np.ndarray]:
    """Every :class:`SpreadError` of predicted poses ``pred``, true poses ``true``
    ``(n, steps, 3)`` and position covariances ``cov`` ``(n, steps, 2, 2)``."""
    return {e.key: e.of(pred[..., :2], cov, true[..., :2]) for e in SPREAD_ERRORS}


def spread_metrics_of(errors: Mapping[str, np.ndarray], suffix: str = "") -> dict[str, float]:
    """Every spread metric from :func:`spread_errors` (names with ``suffix``)."""
    return {m.name + suffix: m.value(errors[m.error.key]) for m in SPREAD_METRICS}


def file_scores(pred: np.ndarray, true: np.ndarray, cov: np.ndarray,
                calibrated: np.ndarray) -> dict[str, float]:
    """The :data:`FILE_SCORES` of one file (sampling seeded: reproducible)."""
    samples = uncertainty.sample_paths(pred[..., :2], cov, SAMPLES, np.random.default_rng(0))
    ade, fde = uncertainty.min_ade_fde(samples, true[..., :2])
    return {"minADE20": float(ade.mean()), "minFDE20": float(fde.mean()),
            "MISCAL": float(uncertainty.miscalibration_area(
                pred[..., :2], cov, true[..., :2]).mean()),
            f"MISCAL{CALIBRATED}": float(uncertainty.miscalibration_area(
                pred[..., :2], calibrated, true[..., :2]).mean())}


def spread_scores(pred: np.ndarray, true: np.ndarray,
                  spread: Spread) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """A file's Gaussians scored as predicted and recalibrated (keys and names with
    :data:`CALIBRATED`): every :class:`SpreadError` per window and step, and the spread
    metrics with the :data:`FILE_SCORES`."""
    calibrated = spread.calibrated()
    errors: dict[str, np.ndarray] = {}
    metrics: dict[str, float] = {}
    for cov, suffix in ((spread.cov, ""), (calibrated, CALIBRATED)):
        scored = spread_errors(pred, true, cov)
        errors.update({k + suffix: v for k, v in scored.items()})
        metrics.update(spread_metrics_of(scored, suffix))
    metrics.update(file_scores(pred, true, spread.cov, calibrated))
    return errors, metrics


def step_errors(pred: np.ndarray, true: np.ndarray) -> dict[str, np.ndarray]:
    """Every :class:`StepError`, ``(windows, steps)`` each, keyed by its ``key``."""
    return {e.key: e.of(pred, true) for e in STEP_ERRORS}


def metrics_of(errors: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Every metric of a set of windows from its :func:`step_errors`."""
    return {m.name: m.value(errors[m.error.key]) for m in METRICS}


def summarize(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Every metric (MDE/FDE [m], MAE/FAE [deg] ...) of predicted against true poses."""
    return metrics_of(step_errors(pred, true))


# --- per-horizon and per-window errors (report stage) ----------------------------------


def horizon_errors(pred: np.ndarray, true: np.ndarray) -> dict[str, np.ndarray]:
    """Mean of each step error per predicted step over windows: ``{"DE_m": (steps,),
    "AE_deg": (steps,)}``. Their means over steps are ``summarize``'s MDE and MAE, their
    last entries FDE and FAE."""
    return horizon_means(step_errors(pred, true))


def horizon_means(errors: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Each step error ``(windows, steps)`` of ``errors`` averaged over windows."""
    return {k: v.mean(axis=0) for k, v in errors.items()}


def window_errors(pred: np.ndarray, true: np.ndarray) -> dict[str, np.ndarray]:
    """Every metric of every window, ``(windows,)`` each.

    The mean over windows of each entry is the corresponding :func:`summarize` value; these
    are the paired samples of :func:`paired_sign_flip_test` and :func:`bootstrap_mean_ci`.
    """
    errors = step_errors(pred, true)
    return {m.name: m.per_window(errors[m.error.key]) for m in METRICS}


# --- paired comparisons ------------------------------------------------------------------


def _cluster_sums(diff: np.ndarray,
                  groups: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Per-cluster sums and counts of ``diff`` (every sample its own cluster without groups)."""
    diff = np.asarray(diff, dtype=np.float64).reshape(-1)
    if not np.isfinite(diff).all():
        raise ValueError("paired differences contain NaN or inf")
    if groups is None:
        return diff, np.ones_like(diff)
    groups = np.asarray(groups).reshape(-1)
    if groups.shape != diff.shape:
        raise ValueError(f"groups has {groups.size} entries for {diff.size} differences")
    _, inverse = np.unique(groups, return_inverse=True)
    return (np.bincount(inverse, weights=diff),
            np.bincount(inverse).astype(np.float64))


def paired_sign_flip_test(diff: np.ndarray, groups: np.ndarray | None = None, *,
                          n_perm: int = 10_000, seed: int = 0,
                          exact_max_clusters: int = 16) -> float:
    """Two-sided p-value of ``mean(diff) == 0`` by a paired sign-flip permutation test.

    ``diff`` holds per-sample paired differences (method B minus method A on the same
    window). Under the null hypothesis the two methods are exchangeable, so each difference
    is as likely to carry either sign. With ``groups`` (e.g. a session id per window) whole
    clusters flip together, which keeps the test valid when samples inside a cluster are
    correlated (overlapping windows of one session). The statistic is the mean difference
    over samples. All ``2**clusters`` sign patterns are enumerated when there are at most
    ``exact_max_clusters`` clusters (exact p); otherwise ``n_perm`` seeded random patterns
    are drawn and ``p = (1 + hits) / (1 + n_perm)`` (never 0). Identical methods (all
    differences 0) give ``p = 1``.
    """
    sums, counts = _cluster_sums(diff, groups)
    if sums.size == 0:
        raise ValueError("no paired differences")
    total = counts.sum()
    observed = abs(sums.sum()) / total
    tol = 1e-12 * max(float(np.abs(sums).sum()) / total, 1e-300)
    c = sums.size
    if c <= exact_max_clusters:
        codes = np.arange(2 ** c, dtype=np.int64)[:, None]
        signs = 1.0 - 2.0 * ((codes >> np.arange(c)) & 1)
        stats = np.abs(signs @ sums) / total
        return float(np.mean(stats >= observed - tol))
    rng = np.random.default_rng(seed)
    hits = 0
    block = max(1, min(n_perm, 2_000_000 // c))
    done = 0
    while done < n_perm:
        m = min(block, n_perm - done)
        signs = rng.integers(0, 2, size=(m, c), dtype=np.int8) * 2 - 1
        hits += int(np.count_nonzero(np.abs(signs @ sums) / total >= observed - tol))
        done += m
    return float((1 + hits) / (1 + n_perm))


def bootstrap_mean_ci(diff: np.ndarray, groups: np.ndarray | None = None, *,
                      n_boot: int = 2000, level: float = 0.95,
                      seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean of ``diff``.

    With ``groups`` whole clusters (sessions) are resampled with replacement and the mean
    is taken over all samples of the drawn clusters (a cluster bootstrap); without, single
    samples are resampled. Seeded, so the report is reproducible.
    """
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    sums, counts = _cluster_sums(diff, groups)
    c = sums.size
    if c == 0:
        raise ValueError("no paired differences")
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    block = max(1, min(n_boot, 2_000_000 // c))
    for lo in range(0, n_boot, block):
        idx = rng.integers(0, c, size=(min(block, n_boot - lo), c))
        means[lo:lo + idx.shape[0]] = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)
    alpha = (1 - level) / 2
    lo_q, hi_q = np.quantile(means, [alpha, 1 - alpha])
    return float(lo_q), float(hi_q)


def wilcoxon_p(diff: np.ndarray) -> float:
    """Two-sided Wilcoxon signed-rank p-value of paired differences (scipy).

    Zero differences are dropped (``zero_method="wilcox"``); all-zero differences give 1.
    Treats every difference as independent, which overlapping windows are not: prefer
    :func:`paired_sign_flip_test` with session groups for inference.
    """
    from scipy.stats import wilcoxon  # here, not at the top: scipy.stats takes ~0.8 s to import

    diff = np.asarray(diff, dtype=np.float64).reshape(-1)
    nonzero = diff[diff != 0]
    if nonzero.size == 0:
        return 1.0
    return float(wilcoxon(nonzero, zero_method="wilcox", alternative="two-sided").pvalue)
