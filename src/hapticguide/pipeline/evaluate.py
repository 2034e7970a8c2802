"""Every prediction file's test metrics, on the MLflow fold run that wrote it.

The stages that predict (``train``, ``ridge``, ``baselines``) write prediction files and
tag the fold run of each with its path (:data:`hapticguide.pipeline.tracking.PREDICTIONS_TAG`);
they compute no test metric. :func:`run_evaluate` (called by the ``track`` stage on every
``dvc repro``) scores each file with the metric registry
(:data:`hapticguide.evaluation.metrics.METRICS`; for a file with a spread also
``SPREAD_METRICS``, raw and recalibrated, and ``FILE_SCORES``) and logs on the file's fold
run ``test_<metric>`` and the horizon curves ``test_<step error>`` (step = the predicted
tick, 1-based), then on each parent the fold mean and std
(:func:`hapticguide.pipeline.tracking.update_parent`), wherever the store lacks them: so
editing a metric reruns the scoring, never a training.

Which run wrote a file: the newest fold run tagged with the file's path whose stage's
``content_key`` is the stage's now (its params and inputs: the execution that made the
file on disk). A file whose run is not found is listed with the reason in the account;
nothing is dropped silently.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hapticguide.config import Params
from hapticguide.data.predictions import prediction_files, read_predictions
from hapticguide.evaluation.metrics import (
    CALIBRATED,
    FILE_SCORES,
    METRIC_NAMES,
    SPREAD_METRIC_NAMES,
    horizon_means,
    metrics_of,
    spread_scores,
    step_errors,
)
from hapticguide.pipeline import tracking
from hapticguide.pipeline.stage_identity import dvc_md5

#: fold-run tag: what its test metrics were computed from (:func:`evaluation_key`)
EVALUATION_TAG = "evaluation"


def file_metrics(path: Path) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """The metrics (``{name: value}``) and horizon curves (``{step error: (steps,)}``) of
    one prediction file; for a file with a spread also the scores of its Gaussians, as
    predicted and recalibrated (``_cal``), and its :data:`FILE_SCORES`."""
    p = read_predictions(path)
    errors = step_errors(p.pred, p.true)
    metrics, curves = metrics_of(errors), horizon_means(errors)
    if p.spread is not None:
        spread_errors, spread_metrics = spread_scores(p.pred, p.true, p.spread)
        metrics.update(spread_metrics)
        curves.update(horizon_means(spread_errors))
    return metrics, curves


def current_runs(params: Params, root: Path | str) -> dict[str, Any]:
    """``{prediction file: fold run}`` for every file under ``root`` some fold run is tagged
    with: the newest run whose stage's ``content_key`` is the stage's now."""
    exp = tracking.setup()
    runs = tracking.MlflowClient().search_runs(
        [exp], filter_string=(f"tags.role = 'fold' and tags.{tracking.PREDICTIONS_TAG} LIKE "
                              f"'{Path(root).as_posix()}/%'"),
        order_by=["attributes.start_time DESC"], max_results=50_000)
    current = tracking.current_content_keys(params, (r.data.tags.get("stage", "")
                                                      for r in runs))
    out: dict[str, Any] = {}
    for run in runs:
        tags = run.data.tags
        path, key = tags[tracking.PREDICTIONS_TAG], current.get(tags.get("stage", ""))
        # a stage dvc.yaml no longer declares has no current key: never current
        if path not in out and key is not None and tags.get("content_key") == key:
            out[path] = run
    return out


def log_file(run_id: str, metrics: Mapping[str, float],
             curves: Mapping[str, np.ndarray]) -> None:
    """``test_<metric>`` (step 0) and ``test_<step error>`` (step = predicted tick)."""
    tracking.log_curves(run_id, {
        **{f"test_{k}": {0: v} for k, v in metrics.items()},
        **{f"test_{k}": dict(enumerate(curve, start=1)) for k, curve in curves.items()}})


def evaluation_key(path: Path | str) -> str:
    """What a fold run's test metrics were computed from: the prediction file's md5 and
    the scoring code's (tag ``evaluation``). A run whose tag differs is scored again, so
    an edited metric reaches every run on the next ``dvc repro``, and an unchanged one
    is not logged twice."""
    import hashlib

    from hapticguide.data import predictions
    from hapticguide.evaluation import metrics, uncertainty

    parts = [dvc_md5(path), *(dvc_md5(m.__file__) for m in (metrics, uncertainty, predictions))]
    return hashlib.sha256(":".join(parts).encode()).hexdigest()[:16]


def run_evaluate(params: Params, files: Sequence[Path] | None = None,
                 progress: bool = True) -> dict[str, Any]:
    """Log the test metrics of every prediction file on its current fold run where the
    store lacks them (:func:`evaluation_key`), then the fold means on those runs'
    parents and on any current parent still without them; returns the account.

    ``files``: the prediction files to score (default: every one under
    ``train.predictions_dir``). Account: ``{"files", "runs_updated", "runs_current",
    "parents_updated", "without_run": {file: reason}, "metrics": [names]}``.
    """
    files = list(prediction_files(params.train.predictions_dir) if files is None else files)
    if not files:
        raise ValueError(f"no prediction files under {params.train.predictions_dir}: run "
                         "the train, ridge and baselines stages first")
    runs = current_runs(params, params.train.predictions_dir)
    without: dict[str, str] = {}
    parents: dict[str, set[int]] = {}
    updated: set[str] = set()
    logged = 0
    for path in tqdm(files, desc="evaluate", unit="file", disable=not progress):
        run = runs.get(Path(path).as_posix())
        if run is None:
            without[str(path)] = ("no fold run of the stage that wrote it, as the stage is "
                                  "now (params and inputs), is tagged with it in "
                                  f"{tracking.tracking_uri()}: rerun that stage with this "
                                  "tracking store")
            continue
        parent = run.data.tags.get("mlflow.parentRunId")
        if parent:
            parents.setdefault(parent, set()).add(int(run.data.tags["fold"]))
        key = evaluation_key(path)
        if run.data.tags.get(EVALUATION_TAG) == key:
            continue
        log_file(run.info.run_id, *file_metrics(path))
        tracking.MlflowClient().set_tag(run.info.run_id, EVALUATION_TAG, key)
        updated.add(parent or "")
        logged += 1
    names = [f"test_{m}" for m in (*METRIC_NAMES, *SPREAD_METRIC_NAMES, *FILE_SCORES,
                                   *(m + CALIBRATED for m in SPREAD_METRIC_NAMES))]
    stale = [p for p, folds in parents.items() if p in updated or "test_MDE_mean" not in
             tracking.MlflowClient().get_run(p).data.metrics]
    for parent in stale:  # a parent without spreads has none of theirs
        tracking.update_parent(parent, names, folds=sorted(parents[parent]))
    account = {"files": len(files), "runs_updated": logged,
               "runs_current": len(files) - len(without) - logged,
               "parents_updated": len(stale), "without_run": without,
               "metrics": list(METRIC_NAMES)}
    if without:
        print(f"warning: {len(without)} of {len(files)} prediction files have no MLflow run "
              f"in {tracking.tracking_uri()} to log on")
    return account
