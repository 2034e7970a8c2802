"""Baselines stage: fit the non-learned predictors per fold, write predictions, log MLflow.

For every fold of a protocol (``data/folds.json``) and every method of
``baselines.methods`` (:mod:`hapticguide.evaluation.baselines`):

1. fit on the fold's ``train`` sessions only (only ``delayed_robot`` has a parameter, the
   delay ``n`` in ``0..baselines.max_delay_steps``);
2. predict the fold's evaluation windows (:func:`hapticguide.data.windows.test_windows`, the
   same set the GRU stage scores), with the Gaussian of the method's residuals on the
   fold's ``val`` windows (:func:`hapticguide.evaluation.uncertainty.residual_spread`, as
   the point GRUs are given one), so the uncertainty figures have a model-free yardstick;
3. write ``<train.predictions_dir>/<protocol>/<method>/fold-<k>.parquet``
   (:func:`hapticguide.data.predictions.write_predictions`);
4. log one MLflow run per (method, fold), nested under the parent run of
   (kind ``baseline``, protocol, modality = method), tagged with its prediction file:
   params (``n`` and its search range for ``delayed_robot``, session and window counts)
   and the delay curve (metric ``train_delay_distance_m`` with step = delay). The test
   metrics and horizon curves are the ``evaluate`` stage's, computed from the file as the
   report computes them.

Prediction files of folds the protocol no longer has (an earlier ``folds.json``) are
removed from the method folders this run writes, so the report never mixes fold layouts.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hapticguide.config import Params
from hapticguide.data.folds import PROTOCOLS, iter_folds, load_folds
from hapticguide.data.predictions import predictions_of, remove_stale_folds, write_predictions
from hapticguide.data.windows import (
    fold_windows,
    load_windows,
    test_windows,
    window_arrays,
)
from hapticguide.evaluation.baselines import (
    METHODS,
    check_max_delay,
    fit_baseline,
    predict_baseline,
)
from hapticguide.evaluation.uncertainty import residual_spread

__all__ = ["run_baselines", "stage_name"]


def stage_name(protocol: str) -> str:
    """The DVC stage name logged on every run (``baselines@<protocol>``)."""
    return f"baselines@{protocol}"


def run_baselines(params: Params, protocol: str, *, methods: Sequence[str] | None = None,
                  track: bool = True) -> dict[str, Any]:
    """The ``baselines@<protocol>`` stage; returns a summary.

    ``methods`` defaults to ``params.baselines.methods``; ``track=False`` skips MLflow
    (ad-hoc use). Summary: ``{"protocol", "stage", "methods", "folds": {k: {"n",
    "delay_distance_m", "train_sessions", "train_windows", "test_sessions",
    "test_windows"}}, "files": [...], "removed": [...], "seconds"}`` (the metrics of the
    files: the ``evaluate`` stage).
    """
    start = time.perf_counter()
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; have {list(PROTOCOLS)}")
    methods = list(params.baselines.methods if methods is None else methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ValueError(f"unknown baseline methods {unknown}; have {list(METHODS)}")
    folds = load_folds(params.folds.out)
    wa = window_arrays(load_windows(params.windows.out_dir))
    if "delayed_robot" in methods:
        check_max_delay(params.baselines.max_delay_steps, wa)
    root = Path(params.train.predictions_dir)
    stage = stage_name(protocol)

    if track:
        from hapticguide.pipeline import run_journal, tracking
        tracking.setup()  # an unreachable store fails now, not after the fitting
    runs = []

    summary: dict[str, Any] = {"protocol": protocol, "stage": stage, "methods": methods,
                               "folds": {}, "files": [], "removed": []}
    fold_ids = []
    for fold in iter_folds(folds, protocol):
        k = fold.fold
        fold_ids.append(k)
        train = fold_windows(wa, fold, "train")
        val = fold_windows(wa, fold, "val")
        test = test_windows(wa, fold)
        if len(test) == 0:
            raise ValueError(f"{fold.name}: no test windows (folds.json and window "
                             "shards come from different runs? rerun the windows stage)")
        counts = {"train_sessions": len(fold.train), "train_windows": len(train),
                  "val_windows": len(val), "test_sessions": len(fold.test),
                  "test_windows": len(test)}
        info: dict[str, Any] = dict(counts)
        for method in methods:
            fitted = fit_baseline(method, train, params.baselines.max_delay_steps)
            pred = predict_baseline(method, test, fitted)
            obs = test.obs_steps
            spread = residual_spread((predict_baseline(method, val, fitted),
                                      val.human_world[:, obs:], val.robot_window[:, obs:, 2]),
                                     test.robot_window[:, obs:, 2])
            path = write_predictions(predictions_of(test, pred, protocol, k, method,
                                                    spread=spread), root)
            summary["files"].append(str(path))
            if method == "delayed_robot":
                info.update(n=fitted["n"], delay_distance_m=fitted["curve"][fitted["n"]])
            if not track:
                continue
            run_params: dict[str, Any] = {"method": method, "protocol": protocol, "fold": k,
                                          **counts, "fit_on": "train",
                                          "obs_steps": test.obs_steps,
                                          "pred_steps": test.pred_steps,
                                          "predictions": str(path)}
            curves = {}
            if method == "delayed_robot":
                run_params.update(n=fitted["n"],
                                  max_delay_steps=params.baselines.max_delay_steps)
                curves["train_delay_distance_m"] = fitted["curve"]
            runs.append(run_journal.fitted_fold(tracking.BASELINE_KIND, method, protocol,
                                                fold, run_params, [params.windows.out_dir],
                                                path, curves))
        summary["folds"][k] = info
    summary["removed"] = [str(p) for p in remove_stale_folds(root, protocol, methods, fold_ids)]
    if track:
        published = run_journal.write_and_publish(
            run_journal.Journal(tracking.identity(stage, params), runs),
            params.tracking.journal_dir)
        summary["parents"] = {m: published.parents[(tracking.BASELINE_KIND, protocol, m)]
                              for m in methods}
    summary["seconds"] = time.perf_counter() - start
    return summary
