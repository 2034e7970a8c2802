"""Ridge regression on the GRU's own inputs: the linear reference every GRU variant must beat.

**Our addition** (the paper has no linear model). For each variant (R, R+H, R+D, R+H+D)
and fold the inputs are exactly the GRU's (:func:`hapticguide.data.fold_inputs.prepare_fold`: the
fold's normalizers, fitted on its training sessions):

* features: normalized R on the ticks the GRU reads (``0 .. obs + pred - 2``; the last
  tick of a window is never an input) and the normalized state (P, and H and the depth
  latents D where the variant has them) on the ``obs`` observed ticks, flattened;
* target: the change of normalized P from the last observed tick to each predicted tick
  (the GRU's residual form), flattened;
* fit: closed-form ridge with an unpenalized intercept on the training sessions, one
  solution per penalty of ``ridge.penalties`` (one eigendecomposition serves them all);
  the penalty with the lowest validation loss (the GRU's loss: MSE of normalized P on the
  fold's validation sessions) is kept; test sessions are never seen.

Predictions go to ``<train.predictions_dir>/<protocol>/ridge_<modality>/fold-<k>.parquet``,
scored on the same evaluation windows as the GRU, and each fold is an MLflow run (kind
``baseline``) like the other baselines.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.fold_inputs import FoldData, data_inputs, prepare_fold
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.geometry import compose


def features(d: FoldData) -> np.ndarray:
    """``(n, features)``: R on the ticks the GRU reads, the observed state, flattened."""
    steps = d.state.shape[1] + d.target.shape[1] - 1
    return np.concatenate([d.robot[:, :steps].reshape(len(d.robot), -1),
                           d.state.reshape(len(d.state), -1)], axis=1)


def residual_target(d: FoldData) -> np.ndarray:
    """``(n, pred * 3)``: normalized P of each predicted tick minus the last observed P."""
    return (d.target - d.state[:, -1:, :3]).reshape(len(d.target), -1)


@dataclass
class Ridge:
    """A fitted ridge map ``y = (x - x_mean) @ coef + y_mean``."""

    x_mean: np.ndarray
    y_mean: np.ndarray
    coef: np.ndarray
    penalty: float
    val_loss: dict[float, float]  # validation MSE of every penalty tried

    def predict_p(self, d: FoldData) -> np.ndarray:
        """Normalized P ``(n, pred, 3)`` of the predicted ticks."""
        y = (features(d) - self.x_mean) @ self.coef + self.y_mean
        return d.state[:, -1:, :3] + y.reshape(len(d.state), -1, 3)


def fit_ridge(train: FoldData, val: FoldData, penalties: list[float]) -> Ridge:
    """Closed-form fit on ``train`` for every penalty; keep the best on ``val``."""
    x, y = features(train), residual_target(train)
    x_mean, y_mean = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - x_mean, y - y_mean
    evals, evecs = np.linalg.eigh(xc.T @ xc)
    proj = evecs.T @ (xc.T @ yc)
    fits: dict[float, np.ndarray] = {}
    losses: dict[float, float] = {}
    for lam in penalties:
        coef = evecs @ (proj / (evals + lam)[:, None])
        fits[lam] = coef
        fit = Ridge(x_mean, y_mean, coef, lam, {})
        losses[lam] = float(np.mean((fit.predict_p(val) - val.target) ** 2))
    best = min(penalties, key=lambda lam: losses[lam])
    return Ridge(x_mean, y_mean, fits[best], best, losses)


def run_ridge_stage(params: Params, protocol: str, *, track: bool = True) -> dict[str, Any]:
    """The ``ridge@<protocol>`` stage: every variant of ``train.modalities``, every fold.

    Returns ``{modality: {fold: {"penalty", "predictions"}}}`` (the file's metrics: the
    ``evaluate`` stage).
    """
    from hapticguide.data.predictions import (
        predictions_of,
        remove_stale_folds,
        ridge_method,
        write_predictions,
    )

    folds = load_folds(params.folds.out)
    fold_list = list(iter_folds(folds, protocol))
    if not fold_list:
        raise ValueError(f"protocol {protocol!r} has no folds in {params.folds.out}")
    wa = window_arrays(load_windows(params.windows.out_dir))
    root = params.train.predictions_dir
    stage = f"ridge@{protocol}"
    if track:
        from hapticguide.pipeline import run_journal, tracking
        tracking.setup()  # an unreachable store fails now, not after the fitting
    runs = []
    out: dict[str, Any] = {}
    for modality in params.train.modalities:
        method = ridge_method(modality)
        out[modality] = {}
        for fold in fold_list:
            setup = prepare_fold(params, protocol, modality, fold, wa)
            model = fit_ridge(setup.train, setup.val, params.ridge.penalties)
            test = setup.test
            rel = setup.norm.inverse_transform(model.predict_p(test), registry.PERSON)
            pred = compose(test.windows.robot_window[:, test.windows.obs_steps:], rel)
            path = write_predictions(predictions_of(test.windows, pred, protocol, setup.fold,
                                                    method), root)
            out[modality][setup.fold] = {"penalty": model.penalty, "predictions": str(path)}
            if track:
                run_params = {"method": method, "protocol": protocol, "fold": setup.fold,
                              "inputs": registry.label(modality), "penalty": model.penalty,
                              "train_windows": len(setup.train.target),
                              "val_windows": len(setup.val.target),
                              "test_windows": len(test.target), "predictions": str(path)}
                curve = {i: v for i, v in enumerate(model.val_loss.values())}
                runs.append(run_journal.fitted_fold(
                    tracking.BASELINE_KIND, method, protocol, fold, run_params,
                    data_inputs(params, protocol, modality), path,
                    {"val_loss_by_penalty_index": curve}))
        remove_stale_folds(root, protocol, [method], [f.fold for f in fold_list])
    if track:
        run_journal.write_and_publish(run_journal.Journal(tracking.identity(stage, params),
                                                          runs),
                                      params.tracking.journal_dir)
    return out
