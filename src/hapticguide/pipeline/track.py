"""The ``track`` stage: the configured MLflow store gets whatever of this workspace it lacks.

DVC skips a stage whose inputs did not change, but the tracking store is not one of its
inputs: a fresh clone retrains and gets bit-identical prediction files, so ``evaluate`` and
``report`` would be skipped and the new store's runs would never see a test metric; outputs
pulled from a DVC remote, a new ``MLFLOW_TRACKING_URI`` or a deleted ``mlflow.db`` would
give a store without any run. So this stage runs on every ``dvc repro``
(``always_changed``) and fills in, from the files on disk, only what is absent:

1. every run journal (:mod:`hapticguide.pipeline.run_journal`) of a current stage
   execution: the fold runs and parents of ``train``, ``ridge`` and ``baselines``, with
   their histories, datasets and models;
2. the test metrics of every prediction file on its current fold run, and the fold means
   on the parents (:func:`hapticguide.pipeline.evaluate.run_evaluate`; a run already
   scored from the same file with the same scoring code is left alone);
3. the report's seed SDs and verdicts on the parents, and the report run
   (:func:`hapticguide.pipeline.report.log_report`).

On a complete store it makes nothing and takes seconds. Its account names the store it
describes and is printed, not written to ``reports/``: a committed file could only speak
of the store on the machine that committed it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tqdm import tqdm

from hapticguide.config import Params
from hapticguide.data.predictions import prediction_files
from hapticguide.pipeline import gru_models, run_journal, tracking
from hapticguide.pipeline.evaluate import run_evaluate
from hapticguide.pipeline.report import log_report
from hapticguide.pipeline.stage_identity import declared_outs

#: the report stage's output folder (its ``cmd`` in ``dvc.yaml`` writes there)
REPORT_DIR = Path("reports")


def report_files(params: Params, root: Path) -> list[Path]:
    """The files the report stage declares (folders expanded), as they are on disk."""
    out: list[Path] = []
    for name in declared_outs("report", params, root / "dvc.yaml"):
        path = Path(name)
        out += sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]
    return [f for f in out if f.is_file()]


def run_track(params: Params, progress: bool = True) -> dict[str, Any]:
    """The ``track`` stage; returns its account: ``{"store", "runs_made": {stage: n},
    "stale_journals": {file: why}, "evaluation": <run_evaluate's account>, "report":
    {"run_id", "parents_checked", "parents_disagreeing"}}``."""
    tracking.setup()
    root = tracking.workspace()
    made: dict[str, int] = {}
    stale: dict[str, str] = {}
    found = {path: run_journal.Journal.read(path)
             for path in run_journal.journals(params.tracking.journal_dir)}
    # one pass over the stages' inputs: their hashes are shared (every stage reads the windows)
    current = tracking.current_content_keys(params, (j.identity.stage for j in found.values()))
    for path, journal in found.items():
        stage = journal.identity.stage
        if current.get(stage) != journal.identity.content_key:
            stale[str(path)] = (f"stage {stage} is not current (dvc.yaml no longer declares "
                                "it, or its params or inputs changed since): not published")
            continue
        made[stage] = run_journal.publish(
            journal, lambda runs, s=stage: tqdm(runs, desc=f"track {s}", unit="run",
                                                disable=not progress),
            gru_models.log_gru_model).made
    evaluation = run_evaluate(params, progress=progress)
    metrics = REPORT_DIR / "metrics.json"
    if not metrics.is_file():
        raise ValueError(f"{metrics} is missing: run the report stage first")
    reported = log_report(params, REPORT_DIR, json.loads(metrics.read_text()),
                          report_files(params, root),
                          prediction_files(params.train.predictions_dir))
    parents = reported["parents"]
    return {"store": tracking.tracking_uri(), "runs_made": made, "stale_journals": stale,
            "evaluation": evaluation,
            "report": {"run_id": reported["run_id"], "parents_checked": len(parents),
                       "parents_disagreeing": sorted(k for k, p in parents.items()
                                                     if not p["agrees"])}}
