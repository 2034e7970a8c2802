"""What a stage logs to MLflow, kept as a file beside its outputs, so any store can get it.

A stage that makes fold runs (``train``, ``ridge``, ``baselines``) describes each run as a
:class:`RunSpec` (kind, protocol, method, fold, seed, params, tags, curves, metrics, the
data it used, the model checkpoint) and writes them all, with the stage's
:class:`~hapticguide.pipeline.stage_identity.StageIdentity`, to its journal
``<tracking.journal_dir>/<stage>.json`` (a DVC output of the stage). :func:`publish` puts a journal
into the configured store, creating only the runs the store lacks: the stage calls it as it
finishes, and the ``track`` stage calls it again on every ``dvc repro``, so a store that
never saw the execution (a fresh clone whose outputs came from DVC's cache or remote, a new
``MLFLOW_TRACKING_URI``, a deleted ``mlflow.db``) still gets every run
(docs/tracking.md, "A complete store").

A run is found again by its execution's ``identity`` tag and its (kind, method, fold,
seed): publishing a journal twice makes its runs once.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from hapticguide.data.folds import Fold
from hapticguide.io import atomic_write_json
from hapticguide.pipeline import tracking
from hapticguide.pipeline.stage_identity import StageIdentity

JOURNAL_VERSION = 1


@dataclass
class RunSpec:
    """One fold run as its stage logs it. ``parent_metrics``: the children's metrics the
    parent aggregates when this run is published (``update_parent``)."""

    kind: str
    protocol: str
    modality: str  # the method's label (``R+H``, ``delayed_robot``)
    fold: Fold
    params: dict[str, Any]
    inputs: list[str]  # data inputs, as dataset inputs per split (tracking.log_datasets)
    seed: int | None = None
    predictions: str | None = None
    tags: dict[str, str] = field(default_factory=dict)
    curves: dict[str, dict[int, float]] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    checkpoint: str | None = None  # a GRU checkpoint, logged as the run's pyfunc model
    parent_metrics: list[str] = field(default_factory=list)

    @property
    def parent_key(self) -> tuple[str, str, str]:
        """The parent run it belongs to, within its execution."""
        return (self.kind, self.protocol, self.modality)

    @property
    def key(self) -> tuple[str, str, str, str]:
        """What tells this run from its execution's others."""
        return (self.kind, self.modality, str(self.fold.fold),
                "" if self.seed is None else str(self.seed))

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["fold"] = self.fold.to_dict()
        out["curves"] = {n: {str(s): v for s, v in c.items()} for n, c in self.curves.items()}
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunSpec:
        return cls(**{**d, "fold": Fold.from_dict(d["fold"]),
                      "curves": {n: {int(s): float(v) for s, v in c.items()}
                                 for n, c in d["curves"].items()}})


@dataclass
class Journal:
    """A stage execution's identity and the fold runs it makes."""

    identity: StageIdentity
    runs: list[RunSpec] = field(default_factory=list)

    def write(self, journal_dir: Path | str) -> Path:
        ident = asdict(self.identity)
        for derived in ("content_key", "key"):
            ident.pop(derived)
        path = journal_path(self.identity.stage, journal_dir)
        atomic_write_json({"version": JOURNAL_VERSION, "identity": ident,
                           "runs": [r.to_dict() for r in self.runs]}, path)
        return path

    @classmethod
    def read(cls, path: Path | str) -> Journal:
        """A journal file; one of another version or shape is a clear error naming it."""
        try:
            d = json.loads(Path(path).read_text())
            if d.get("version") != JOURNAL_VERSION:
                raise ValueError(f"version {d.get('version')!r}, expected {JOURNAL_VERSION}")
            ident = StageIdentity(**{**d["identity"],
                                     "code_paths": tuple(d["identity"]["code_paths"])})
            return cls(ident, [RunSpec.from_dict(r) for r in d["runs"]])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{path}: not a readable run journal ({err}): rerun its "
                             "stage (dvc repro -f <stage>)") from err


def journal_path(stage: str, journal_dir: Path | str) -> Path:
    """``<journal_dir>/<stage>.json`` (``data/tracking/train@seen-R.json``)."""
    return Path(journal_dir) / f"{stage}.json"


def _present(ident: StageIdentity) -> set[tuple[str, str, str, str]]:
    """The keys of the finished fold runs of execution ``ident`` in the store."""
    exp = tracking.setup()
    runs = tracking.MlflowClient().search_runs(
        [exp], filter_string=(f"tags.role = 'fold' and tags.identity = '{ident.key}' and "
                              "attributes.status = 'FINISHED'"), max_results=50_000)
    return {(r.data.tags.get("kind", ""), r.data.tags.get("modality", ""),
             r.data.tags.get("fold", ""), r.data.tags.get("seed", "")) for r in runs}


#: logs a run's checkpoint as its MLflow model (the GRU's:
#: :func:`hapticguide.pipeline.gru_models.log_gru_model`); passed in, so that a stage
#: without models does not import (and rerun with) the model code
ModelLogger = Callable[[str], None]


def _log_run(spec: RunSpec, parent: str, ident: StageIdentity,
             log_model: ModelLogger | None) -> None:
    import mlflow

    with tracking.fold_run(parent, spec.kind, spec.protocol, spec.modality, spec.fold.fold,
                           ident, spec.params, seed=spec.seed,
                           predictions=spec.predictions) as run:
        tracking.log_datasets(run.info.run_id, ident, spec.inputs, spec.fold)
        tracking.log_curves(run.info.run_id, spec.curves)
        if spec.metrics:
            mlflow.log_metrics(spec.metrics)
        if spec.tags:
            mlflow.set_tags(spec.tags)
        if spec.checkpoint is not None:
            if log_model is None:
                raise ValueError(f"run {spec.key} has a checkpoint but no model logger")
            log_model(spec.checkpoint)


def publish(journal: Journal, progress: Callable[[list], Iterable] | None = None,
            log_model: ModelLogger | None = None) -> Published:
    """Put ``journal``'s runs the store lacks into it, under their parents (found or made),
    and refresh the aggregates of every parent that got one.

    ``progress``: an optional wrapper of the runs to make (a ``tqdm``); ``log_model``:
    what logs a run's checkpoint (needed when the journal has one)."""
    ident = journal.identity
    have = _present(ident)
    missing = [r for r in journal.runs if r.key not in have]
    parents = {pkey: tracking.parent_run(*pkey, ident)
               for pkey in dict.fromkeys(r.parent_key for r in journal.runs)}
    for spec in (progress(missing) if progress else missing):
        _log_run(spec, parents[spec.parent_key], ident, log_model)
    for pkey in {r.parent_key for r in missing}:
        mine = [r for r in journal.runs if r.parent_key == pkey]
        if mine[0].parent_metrics:
            tracking.update_parent(parents[pkey], mine[0].parent_metrics,
                                   folds=sorted({r.fold.fold for r in mine}))
    return Published(parents, len(missing))


@dataclass
class Published:
    """What :func:`publish` did: the parent run of every ``(kind, protocol, modality)`` and
    how many fold runs it made."""

    parents: dict[tuple[str, str, str], str]
    made: int


def fitted_fold(kind: str, method: str, protocol: str, fold: Fold, params: dict[str, Any],
                inputs: Sequence[str], predictions: Path,
                curves: Mapping[str, Mapping[int, float]]) -> RunSpec:
    """The fold run of a fitted (not trained) method, such as a baseline or the ridge:
    params, the data ``inputs`` as datasets, the prediction file (tag) and the fitting
    curves (step = x). ``fold``: the fold's ``folds.json`` entry."""
    return RunSpec(kind=kind, protocol=protocol, modality=method, fold=fold, params=params,
                   inputs=list(inputs), predictions=Path(predictions).as_posix(),
                   curves={n: dict(c) for n, c in curves.items()})


def write_and_publish(journal: Journal, journal_dir: Path | str,
                      progress: Callable[[list], Iterable] | None = None,
                      log_model: ModelLogger | None = None) -> Published:
    """What a stage does as it finishes: its journal to ``journal_dir`` (param
    ``tracking.journal_dir``), then into the store (:func:`publish`)."""
    journal.write(journal_dir)
    return publish(journal, progress, log_model)


def journals(journal_dir: Path | str) -> list[Path]:
    """The journal files in ``journal_dir``."""
    return sorted(Path(journal_dir).glob("*.json"))
