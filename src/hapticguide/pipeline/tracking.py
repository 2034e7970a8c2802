"""MLflow conventions (README, "Experiment tracking"): where runs go, how they are tagged.

* Tracking URI: ``MLFLOW_TRACKING_URI`` if set (a team server), else the embedded SQLite
  database ``mlflow.db`` at the repository root, as an absolute URI. DVC runs queued
  experiments in ``<repo>/.dvc/tmp/exps/...``; the root is taken from above that folder so
  their runs land in the same database. SQLite gets a busy timeout and a new store is
  created under a file lock, so two stages can write at once.
* Artifacts: a local store keeps them in ``<root>/mlruns``; a tracking server
  (``http(s)://``) keeps them in its own artifact store (``mlflow-artifacts:``), so that a
  colleague can download every model (docs/team.md). A server that does not answer, or whose
  experiment keeps its artifacts on one machine's disk, stops the stage before it trains.
* Telemetry is off (``MLFLOW_DISABLE_TELEMETRY``), nothing reaches the network.
* Experiment ``hapticguide``, tagged as model training (``mlflow.experimentKind``), which the
  UI reads to show the model-training pages (the README gives the link that opens on the
  runs). Every run is tagged ``protocol``, ``modality`` (or method), ``fold`` and the tags
  of its stage's identity (:meth:`StageIdentity.tags`: ``stage``, ``git_commit``,
  ``identity``, ``params_hash``, the data inputs' md5s, ``dvc_exp_name``).
* One parent run per (kind, protocol, modality) and stage identity
  (:mod:`hapticguide.pipeline.stage_identity`): an identical rerun adds to it, any change of the
  stage's params, inputs or commit makes a new one. It logs the stage's params and holds
  the fold mean and std of its children's test metrics; a fold trained with several seeds
  (tag ``seed``) counts once, with its seed mean.
* Fold runs list their data as dataset inputs (:func:`log_datasets`).
"""

from __future__ import annotations

import json
import os
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from filelock import FileLock

from hapticguide.config import Params
from hapticguide.pipeline.stage_identity import StageIdentity, dvc_md5, stage_identity

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("MLFLOW_ENABLE_ASYNC_LOGGING", "false")
# a model logged per fold run would print two artifact-download bars each
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")

import mlflow  # imported after the telemetry switch above
from mlflow.entities import Dataset, DatasetInput, Experiment, InputTag, Param
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

if TYPE_CHECKING:
    from hapticguide.data.folds import Fold

EXPERIMENT = "hapticguide"
#: MLflow 3's UI opens an experiment on its GenAI pages unless it is marked as model training
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}
#: seconds a SQLite writer waits for another's lock (Python's default, 5 s, is too short
#: for a stage logging a model while another logs its epochs)
SQLITE_TIMEOUT_S = 60
MAX_PARAM_CHARS = 6000  # MLflow's limit on a param value
MAX_INPUT_TAG_CHARS = 500  # MLflow's limit on a dataset input's tag value
SPLIT_CONTEXTS = {"train": "training", "val": "validation", "test": "testing"}
#: tag of a fold run: the prediction file it wrote (a path relative to the repository)
PREDICTIONS_TAG = "predictions"
#: ``kind`` of the runs of fitted references (the baselines and the ridge)
BASELINE_KIND = "baseline"
#: ``kind`` of a GRU's runs: the paper's point model (the one the registry registers) and
#: the same variant with the Gaussian head
GRU_KIND, GAUSSIAN_KIND = "gru", "gru_gaussian"
#: seconds a tracking server has to answer its health check before a stage gives up
HEALTH_TIMEOUT_S = 10


def workspace(start: Path | None = None) -> Path:
    """The folder holding the ``dvc.yaml`` this stage runs from (a DVC queued experiment
    runs in its own copy under ``.dvc/tmp/exps/``)."""
    here = (start or Path.cwd()).resolve()
    for p in (here, *here.parents):
        if (p / "dvc.yaml").is_file():
            return p
    return here


def repo_root(start: Path | None = None) -> Path:
    """The project root, also from inside a DVC queued-experiment workspace (where the
    tracking store is shared)."""
    here = (start or Path.cwd()).resolve()
    parts = here.parts
    for i in range(len(parts) - 3):
        if parts[i:i + 3] == (".dvc", "tmp", "exps"):
            return Path(*parts[:i])
    return workspace(here)


def tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI``, else the project's SQLite store. SQLite gets a busy timeout
    (``SQLITE_TIMEOUT_S``) so that two stages writing at once (``dvc exp run -j 2``) wait
    for each other instead of failing with "database is locked"."""
    uri = os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{repo_root() / 'mlflow.db'}"
    if uri.startswith("sqlite:") and "timeout=" not in uri:
        uri += ("&" if "?" in uri else "?") + f"timeout={SQLITE_TIMEOUT_S}"
    return uri


def _sqlite_path(uri: str) -> Path | None:
    if not uri.startswith("sqlite:///"):
        return None
    return Path(uri.removeprefix("sqlite:///").split("?", 1)[0])


class TrackingStoreError(ValueError):
    """The tracking store cannot take this stage's runs. A ``ValueError`` so the CLI reports
    it in one line, like a wrong parameter, instead of a traceback."""


def is_server(uri: str) -> bool:
    """Whether ``uri`` is a tracking server (which then also serves the artifacts)."""
    return uri.startswith(("http://", "https://"))


def check_server(uri: str) -> None:
    """Fail at once, naming ``uri``, when the tracking server does not answer.

    MLflow's client retries a refused connection for minutes; a stage should rather stop
    before it trains than lose its runs after. Any HTTP answer counts as alive (a proxy may
    guard ``/health``); only a connection that fails does not.
    """
    try:
        with urllib.request.urlopen(f"{uri.rstrip('/')}/health", timeout=HEALTH_TIMEOUT_S):
            pass
    except urllib.error.HTTPError:
        return
    except OSError as err:  # refused, unknown host, timed out
        reason = getattr(err, "reason", err)
        raise TrackingStoreError(
            f"MLflow tracking server {uri} does not answer ({reason}): start it "
            "(docs/team.md) or unset MLFLOW_TRACKING_URI to use the embedded store") from err


def _create_experiment(client: MlflowClient, served: bool) -> Experiment:
    """The project's experiment, created now: with the server's artifact root when
    ``served``, else ``<root>/mlruns``. Two workstations creating it at once race on the
    unique name (MLflow answers ``RESOURCE_ALREADY_EXISTS`` to the second): the loser
    takes the winner's."""
    location = None if served else (repo_root() / "mlruns").as_uri()
    try:
        exp_id = client.create_experiment(EXPERIMENT, tags=EXPERIMENT_KIND,
                                          artifact_location=location)
    except MlflowException as err:
        if err.error_code != "RESOURCE_ALREADY_EXISTS":
            raise
        return client.get_experiment_by_name(EXPERIMENT)
    return client.get_experiment(exp_id)


def _check_artifact_location(exp: Experiment, uri: str) -> None:
    """An experiment on a server whose artifacts go to a client's disk (made by an older
    version of this project) would hide every model from the colleagues: refuse it."""
    if exp.artifact_location.startswith(("file:", "/")):
        raise TrackingStoreError(
            f"experiment {EXPERIMENT!r} on {uri} keeps its artifacts at "
            f"{exp.artifact_location}, on one machine's disk: rename it on the server "
            f"(MlflowClient().rename_experiment({exp.experiment_id!r}, "
            f"'{EXPERIMENT}-local')) and rerun, which creates it with the server's store")


def setup() -> str:
    """Point MLflow at the project's store and experiment; returns the experiment id.

    A local store's experiment is created with an absolute artifact location
    (``<root>/mlruns``) so models and plots from any working directory land next to the
    database; a server's takes the server's artifact root. A new SQLite store is created
    under a file lock: two processes creating its tables at once would collide in MLflow's
    schema migrations.
    """
    uri = tracking_uri()
    served = is_server(uri)
    if served:
        check_server(uri)
    db = _sqlite_path(uri)
    lock = FileLock(f"{db}.lock") if db is not None else nullcontext()
    with lock:
        mlflow.set_tracking_uri(uri)
        client = MlflowClient()
        exp = client.get_experiment_by_name(EXPERIMENT) or _create_experiment(client, served)
        if served:
            _check_artifact_location(exp, uri)
        for key, value in EXPERIMENT_KIND.items():  # an experiment made before the tag
            if exp.tags.get(key) != value:
                client.set_experiment_tag(exp.experiment_id, key, value)
    return mlflow.set_experiment(experiment_id=exp.experiment_id).experiment_id


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=workspace(), check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def identity(stage: str, params: Params) -> StageIdentity:
    """The identity of running DVC stage ``stage`` now
    (:mod:`hapticguide.pipeline.stage_identity`)."""
    return stage_identity(stage, params, workspace(), git_commit())


def current_content_keys(params: Params, stages: Iterable[str]) -> dict[str, str]:
    """``{stage: content_key}`` of the stages as their params and inputs are now (stages
    that ``dvc.yaml`` does not declare are left out)."""
    keys = {}
    for stage in set(stages):
        try:
            keys[stage] = identity(stage, params).content_key
        except ValueError:
            continue
    return keys


def parent_run(kind: str, protocol: str, modality: str, ident: StageIdentity) -> str:
    """Id of the parent run of (kind, protocol, modality) for this execution's identity.

    Found again by the tags ``identity`` (an identical rerun adds to it) or created with the
    stage's params and the identity's tags (any change of params, inputs or commit).
    """
    exp = setup()
    client = MlflowClient()
    found = client.search_runs(
        [exp], filter_string=(f"tags.role = 'parent' and tags.kind = '{kind}' and "
                              f"tags.protocol = '{protocol}' and tags.modality = '{modality}' "
                              f"and tags.identity = '{ident.key}'"),
        max_results=1)
    if found:
        return found[0].info.run_id
    run = client.create_run(exp, run_name=f"{kind}-{protocol}-{modality} ({ident.label})",
                            tags={"role": "parent", "kind": kind, "protocol": protocol,
                                  "modality": modality, **ident.tags()})
    client.log_batch(run.info.run_id, params=[
        Param(k, str(v)[:MAX_PARAM_CHARS]) for k, v in sorted(ident.params.items())])
    client.set_terminated(run.info.run_id)
    return run.info.run_id


@contextmanager
def fold_run(parent_id: str, kind: str, protocol: str, modality: str, fold: int,
             ident: StageIdentity, params: dict, seed: int | None = None,
             predictions: Path | str | None = None) -> Iterator[mlflow.ActiveRun]:
    """A nested run for one fold (and seed); an exception marks it FAILED and propagates.

    ``predictions``: the prediction file the run writes (tag ``predictions``), by which
    the ``evaluate`` stage finds the run to log the file's test metrics on."""
    setup()
    tags = {"role": "fold", "kind": kind, "protocol": protocol, "modality": modality,
            "fold": str(fold), "mlflow.parentRunId": parent_id, **ident.tags()}
    if predictions is not None:
        tags[PREDICTIONS_TAG] = Path(predictions).as_posix()
    name = f"{kind}-{protocol}-{modality}-fold{fold}"
    if seed is not None:
        tags["seed"] = str(seed)
        name += f"-seed{seed}"
    with mlflow.start_run(run_name=name, tags=tags) as run:
        mlflow.log_params(params)
        yield run


def log_datasets(run_id: str, ident: StageIdentity, inputs: Sequence[str],
                 fold: Fold) -> None:
    """The data a fold run was trained, validated and scored on, as MLflow dataset inputs.

    Each input (a data dependency of the stage as ``dvc.yaml`` names it, e.g.
    ``data/windows``) is logged once per split of ``fold`` (its ``folds.json`` entry), named
    ``<input>:<split>``, with the input's DVC md5 as digest (the one in ``dvc.lock``), the
    split as context (training / validation / testing) and the split's sessions as tags
    (``sessions`` lists them when they fit MLflow's 500 characters, else names the fold in
    ``folds.json``).
    """
    items = []
    for path in inputs:
        digest = ident.deps.get(path) or dvc_md5(path)
        source = json.dumps({"uri": str(Path(path).resolve())})
        for split, context in SPLIT_CONTEXTS.items():
            sessions = sorted(fold.sessions(split))
            listed = ",".join(sessions)
            if len(listed) > MAX_INPUT_TAG_CHARS:
                listed = f"{len(sessions)} sessions: folds.json, fold {fold.name}, {split}"
            items.append(DatasetInput(
                Dataset(name=f"{path}:{split}", digest=digest, source_type="local",
                        source=source),
                tags=[InputTag("mlflow.data.context", context),
                      InputTag("fold", str(fold.name)),
                      InputTag("sessions_count", str(len(sessions))),
                      InputTag("sessions", listed)]))
    MlflowClient().log_inputs(run_id, datasets=items)


def log_curves(run_id: str, curves: Mapping[str, Mapping[int, float]]) -> None:
    """Metric curves ``{name: {step: value}}`` of one run, one timestamp, in batches of the
    1000 metrics MLflow accepts per call."""
    now = int(time.time() * 1000)
    ms = [mlflow.entities.Metric(name, float(v), now, int(step))
          for name, curve in curves.items() for step, v in curve.items()]
    client = MlflowClient()
    for i in range(0, len(ms), 1000):
        client.log_batch(run_id, metrics=ms[i:i + 1000])


def update_parent(parent_id: str, names: Iterable[str],
                  folds: Iterable[int] | None = None) -> dict:
    """Fold mean/std (``<name>_mean``, ``<name>_std``) of the children's metrics ``names``,
    and ``folds``, logged on the parent.

    A fold's value is the mean over its seeds of the newest finished run per (fold, seed).
    Only ``folds`` count when given (a fold of an older ``folds.json`` does not), and the
    aggregate is logged with the current time so the UI shows the newest values. Each
    stage aggregates what it logs: the training stages their validation figures, the
    ``evaluate`` stage the test metrics.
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
    for name in names:
        vals = [np.mean([m[name] for m in runs]) for runs in per_fold.values()
                if all(name in m for m in runs)]
        if vals:
            agg[f"{name}_mean"] = float(np.mean(vals))
            agg[f"{name}_std"] = float(np.std(vals))
    agg["folds"] = float(len(per_fold))
    now = int(time.time() * 1000)
    client.log_batch(parent_id, metrics=[mlflow.entities.Metric(k, v, now, 0)
                                         for k, v in agg.items()])
    return agg
