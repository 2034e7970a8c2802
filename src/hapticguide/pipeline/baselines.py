"""Baselines stage: fit the non-learned predictors per fold, write predictions, log MLflow.

For every fold of a protocol (``data/folds.json``) and every method of
``baselines.methods`` (:mod:`hapticguide.evaluation.baselines`):

1. fit on the fold's ``train`` sessions only (only ``delayed_robot`` has a parameter, the
   delay ``n`` in ``0..baselines.max_delay_steps``; ``val`` sessions are not used);
2. predict the fold's evaluation windows (:func:`hapticguide.data.windows.test_windows`, the
   same set the GRU stage scores);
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

import numpy as np

from hapticguide.config import Params
from hapticguide.data.folds import PROTOCOLS, iter_folds, load_folds
from hapticguide.data.predictions import (
    Predictions,
    prediction_path,
    write_predictions,
)
from hapticguide.data.windows import (
    WindowArrays,
    evaluation_windows,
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
from hapticguide.io import remove_stale
from hapticguide.pipeline.stage_identity import StageIdentity

__all__ = ["KIND", "evaluation_windows", "log_fold", "predictions_of", "remove_stale_folds",
           "run_baselines",
           "stage_name", "test_windows"]

KIND = "baseline"


def stage_name(protocol: str) -> str:
    """The DVC stage name logged on every run (``baselines@<protocol>``)."""
    return f"baselines@{protocol}"


def predictions_of(wa: WindowArrays, pred: np.ndarray, protocol: str, fold: int,
                   method: str) -> Predictions:
    """The :class:`Predictions` record of ``pred`` on the windows ``wa``."""
    obs = wa.obs_steps
    return Predictions(protocol=protocol, fold=fold, method=method,
                       participant=wa.participant, session=wa.session,
                       start_t_ns=wa.start_t_ns, t_ns=wa.t_ns[:, obs:],
                       pred=pred, true=wa.human_world[:, obs:])


def remove_stale_folds(root: Path | str, protocol: str, methods: Sequence[str],
                 folds: Sequence[int]) -> list[Path]:
    """Delete ``fold-<k>.parquet`` (and leftover ``.tmp``) of folds not in ``folds``."""
    keep = {prediction_path(root, protocol, m, k) for m in methods for k in folds}
    return [f for m in methods
            for f in remove_stale(Path(root) / protocol / m, ["fold-*.parquet", "fold-*.tmp"],
                                  keep)]


def log_fold(parent: str, method: str, protocol: str, fold: dict[str, Any],
             ident: StageIdentity, inputs: Sequence[str], params: dict[str, Any],
             predictions: Path, curves: dict[str, dict[int, float]]) -> None:
    """One nested MLflow run: params, the data ``inputs`` as datasets, the prediction file
    (tag) and fitting curves (step = x). ``fold`` is the fold's ``folds.json`` entry."""
    import mlflow

    from hapticguide.pipeline.tracking import fold_run, log_datasets

    now = int(time.time() * 1000)
    with fold_run(parent, KIND, protocol, method, int(fold["fold"]), ident, params,
                  predictions=predictions) as run:
        log_datasets(run.info.run_id, ident, inputs, fold)
        ms = [mlflow.entities.Metric(name, float(v), now, int(x))
              for name, curve in curves.items() for x, v in curve.items()]
        if ms:
            mlflow.tracking.MlflowClient().log_batch(run.info.run_id, metrics=ms)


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

    parents: dict[str, str] = {}
    ident = None
    if track:
        from hapticguide.pipeline.tracking import identity, parent_run

        ident = identity(stage, params)
        parents = {m: parent_run(KIND, protocol, m, ident) for m in methods}

    summary: dict[str, Any] = {"protocol": protocol, "stage": stage, "methods": methods,
                               "folds": {}, "files": [], "removed": []}
    fold_ids = []
    for fold in iter_folds(folds, protocol):
        k = int(fold["fold"])
        fold_ids.append(k)
        train = fold_windows(wa, fold, "train")
        test = test_windows(wa, fold)
        if len(test) == 0:
            raise ValueError(f"{fold['name']}: no test windows (folds.json and window "
                             "shards come from different runs? rerun the windows stage)")
        counts = {"train_sessions": len(fold["train"]), "train_windows": len(train),
                  "test_sessions": len(fold["test"]), "test_windows": len(test)}
        info: dict[str, Any] = dict(counts)
        for method in methods:
            fitted = fit_baseline(method, train, params.baselines.max_delay_steps)
            pred = predict_baseline(method, test, fitted)
            path = write_predictions(predictions_of(test, pred, protocol, k, method), root)
            summary["files"].append(str(path))
            if method == "delayed_robot":
                info.update(n=fitted["n"], delay_distance_m=fitted["curve"][fitted["n"]])
            if ident is None:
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
            log_fold(parents[method], method, protocol, fold, ident,
                     [params.windows.out_dir], run_params, path, curves)
        summary["folds"][k] = info
    summary["removed"] = [str(p) for p in remove_stale_folds(root, protocol, methods, fold_ids)]
    if track:
        summary["parents"] = {m: parents[m] for m in methods}
    summary["seconds"] = time.perf_counter() - start
    return summary
