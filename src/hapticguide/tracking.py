"""MLflow conventions (README, "Experiment tracking"): where runs go, how they are tagged.

* Tracking URI: ``MLFLOW_TRACKING_URI`` if set (a team server), else the embedded SQLite
  database ``mlflow.db`` at the repository root, as an absolute URI. DVC runs queued
  experiments in ``<repo>/.dvc/tmp/exps/...``; the root is taken from above that folder so
  their runs land in the same database.
* Telemetry is off (``MLFLOW_DISABLE_TELEMETRY``), nothing reaches the network.
* Experiment ``hapticguide``, tagged as model training (``mlflow.experimentKind``), which the
  UI reads to show the model-training pages (the README gives the link that opens on the
  runs). Every run is tagged ``protocol``, ``modality`` (or method), ``fold``, ``stage``
  (the DVC stage) and ``git_commit``.
* Each (kind, protocol, modality) has one parent run (found again by its tags, so reruns do
  not pile up parents) holding the fold mean and std of its children's test metrics; a
  fold trained with several seeds (tag ``seed``) counts once, with its seed mean.
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("MLFLOW_ENABLE_ASYNC_LOGGING", "false")

import mlflow  # imported after the telemetry switch above
from mlflow.tracking import MlflowClient

EXPERIMENT = "hapticguide"
#: MLflow 3's UI opens an experiment on its GenAI pages unless it is marked as model training
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}


def repo_root(start: Path | None = None) -> Path:
    """The project root, also from inside a DVC queued-experiment workspace."""
    here = (start or Path.cwd()).resolve()
    parts = here.parts
    for i in range(len(parts) - 3):
        if parts[i:i + 3] == (".dvc", "tmp", "exps"):
            return Path(*parts[:i])
    for p in (here, *here.parents):
        if (p / "dvc.yaml").is_file():
            return p
    return here


def tracking_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{repo_root() / 'mlflow.db'}"


def setup() -> str:
    """Point MLflow at the project's store and experiment; returns the experiment id.

    The experiment is created with an absolute artifact location (``<root>/mlruns``) so
    models and plots from any working directory land next to the database.
    """
    mlflow.set_tracking_uri(tracking_uri())
    client = MlflowClient()
    exp = client.get_experiment_by_name(EXPERIMENT)
    if exp is None:
        exp_id = client.create_experiment(EXPERIMENT, tags=EXPERIMENT_KIND,
                                          artifact_location=(repo_root() / "mlruns").as_uri())
    else:
        exp_id = exp.experiment_id
        for key, value in EXPERIMENT_KIND.items():  # an experiment made before the tag
            if exp.tags.get(key) != value:
                client.set_experiment_tag(exp_id, key, value)
    return mlflow.set_experiment(experiment_id=exp_id).experiment_id


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=repo_root(), check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def parent_run(kind: str, protocol: str, modality: str, stage: str) -> str:
    """Id of the parent run for (kind, protocol, modality), created once."""
    exp = setup()
    client = MlflowClient()
    found = client.search_runs(
        [exp], filter_string=(f"tags.role = 'parent' and tags.kind = '{kind}' and "
                              f"tags.protocol = '{protocol}' and tags.modality = '{modality}'"),
        max_results=1)
    if found:
        return found[0].info.run_id
    run = client.create_run(exp, run_name=f"{kind}-{protocol}-{modality}", tags={
        "role": "parent", "kind": kind, "protocol": protocol, "modality": modality,
        "stage": stage, "git_commit": git_commit()})
    client.set_terminated(run.info.run_id)
    return run.info.run_id


@contextmanager
def fold_run(parent_id: str, kind: str, protocol: str, modality: str, fold: int, stage: str,
             params: dict, seed: int | None = None) -> Iterator[mlflow.ActiveRun]:
    """A nested run for one fold (and seed); an exception marks it FAILED and propagates."""
    setup()
    tags = {"role": "fold", "kind": kind, "protocol": protocol, "modality": modality,
            "fold": str(fold), "stage": stage, "git_commit": git_commit(),
            "mlflow.parentRunId": parent_id}
    name = f"{kind}-{protocol}-{modality}-fold{fold}"
    if seed is not None:
        tags["seed"] = str(seed)
        name += f"-seed{seed}"
    with mlflow.start_run(run_name=name, tags=tags) as run:
        mlflow.log_params(params)
        yield run


def update_parent(parent_id: str, keys: tuple[str, ...] = ("MDE", "FDE", "MAE", "FAE"),
                  folds: Iterable[int] | None = None) -> dict:
    """Fold mean/std of the newest finished child runs, logged on the parent.

    A fold's value is the mean over its seeds of the newest finished run per (fold, seed).
    Only ``folds`` count when given (a fold of an older ``folds.json`` does not), and the
    aggregate is logged with the current time so the UI shows the newest values.
    """
    client = MlflowClient()
    parent = client.get_run(parent_id)
    children = client.search_runs(
        [parent.info.experiment_id],
        filter_string=f"tags.mlflow.parentRunId = '{parent_id}' and attributes.status = "
                      "'FINISHED'", order_by=["attributes.start_time DESC"])
    wanted = None if folds is None else {str(k) for k in folds}
    latest: dict[tuple[str, str], dict] = {}
    for c in children:
        fold = c.data.tags.get("fold", "?")
        if wanted is None or fold in wanted:
            latest.setdefault((fold, c.data.tags.get("seed", "")), c.data.metrics)
    per_fold: dict[str, list[dict]] = {}
    for (fold, _), metrics in latest.items():
        per_fold.setdefault(fold, []).append(metrics)
    agg = {}
    for k in keys:
        vals = [np.mean([m[f"test_{k}"] for m in runs]) for runs in per_fold.values()
                if all(f"test_{k}" in m for m in runs)]
        if vals:
            agg[f"test_{k}_mean"] = float(np.mean(vals))
            agg[f"test_{k}_std"] = float(np.std(vals))
    agg["folds"] = float(len(per_fold))
    now = int(time.time() * 1000)
    client.log_batch(parent_id, metrics=[mlflow.entities.Metric(k, v, now, 0)
                                         for k, v in agg.items()])
    return agg


def log_gru_model(model, config: dict, checkpoint: Path) -> None:
    """Log a trained GRU (as :class:`~hapticguide.models.gru.PackedGRU`) with a signature.

    The checkpoint file goes with it (``extra_files/``), so the logged model's URI (e.g.
    ``runs:/<run_id>/model``) is all :meth:`hapticguide.predictor.Predictor.load` needs.
    Requirements are given explicitly so MLflow does not scan the environment.
    """
    import mlflow.pytorch
    import torch
    from mlflow.models import infer_signature

    from hapticguide.models.gru import PackedGRU

    obs, pred = config["obs_steps"], config["pred_steps"]
    packed = PackedGRU(model.cpu().eval(), obs, pred)
    example = np.zeros((1, obs + pred, config["n_robot"] + config["n_state"]), np.float32)
    with torch.inference_mode():
        out = packed(torch.from_numpy(example)).numpy()
    mlflow.pytorch.log_model(
        packed, name="model", signature=infer_signature(example, out),
        serialization_format="pickle", extra_files=[str(checkpoint)],
        pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"])
