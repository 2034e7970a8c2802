"""The ``report`` stage: every prediction file -> tables, figures, ``metrics.json``, MLflow.

What each written file holds is :mod:`hapticguide.evaluation.report`'s docstring; this
module runs the evaluation, writes the files under ``reports/`` and logs the report run,
checking every parent run's fold means against the files (:func:`check_parents`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.predictions import gaussian_method, prediction_files
from hapticguide.evaluation.metrics import METRIC_NAMES
from hapticguide.evaluation.paper_ratios import ratios, ratios_markdown
from hapticguide.evaluation.replica_spread import (
    plot_replica_spread,
    replica_markdown,
    summarize_replicas,
)
from hapticguide.evaluation.report import (
    ALPHA,
    N_BOOT,
    N_PERM,
    PAPER_TABLES,
    SEED,
    SUMMARY_KEYS,
    TABLES,
    ablation_markdown,
    aggregate,
    evaluate_predictions,
    labels,
    per_fold_frame,
    source_note,
    spread_predictions,
    table_markdown,
)
from hapticguide.evaluation.report_figures import (
    NothingToPlotError,
    horizon_frame,
    horizon_wide,
    plot_horizon,
    plot_trajectories,
)
from hapticguide.evaluation.shot_calibration import shots_markdown, summarize_shots
from hapticguide.evaluation.uncertainty_report import (
    plot_coverage,
    summarize_uncertainty,
    uncertainty_markdown,
)
from hapticguide.evaluation.unseen_participants import participant_rows, participants_markdown
from hapticguide.evaluation.verdicts import ablation
from hapticguide.io import atomic_write_text, remove_stale
from hapticguide.sim.calibration import calibration_markdown


def data_sources(windows_dir: Path | str) -> set[str]:
    """``source`` metadata (``sim``/``real``) of the synced sessions behind the windows."""
    from hapticguide.data.windows import read_manifest

    try:
        manifest = read_manifest(windows_dir)
    except (FileNotFoundError, ValueError):
        return set()
    out = set()
    for s in manifest.get("sessions", {}).values():
        try:
            meta = pq.read_schema(s["file"]).metadata or {}
        except (OSError, KeyError, TypeError):
            continue
        if b"source" in meta:
            out.add(meta[b"source"].decode())
    return out


def simulator_futures(params: Params) -> dict[tuple[str, str, int], np.ndarray]:
    """The replicated futures of the simulator's truth file; none for real data (no file)."""
    from hapticguide.sim.truth import futures_by_window, read_truth

    path = Path(params.calibration.truth_file)
    if not path.is_file():
        return {}
    sessions, meta = read_truth(path)
    return futures_by_window(sessions, float(meta["tick_hz"]))


def _digest(files: Iterable[Path]) -> str:
    h = hashlib.sha256()
    for f in files:
        h.update(str(f).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


#: parent-run tag: the report stage's content key whose seed SD and verdicts it carries
REPORT_TAG = "report"


def _flat_metrics(abl: Mapping[str, Mapping[str, Any]]) -> dict[str, float]:
    """Headline MLflow metrics: the ablation (the parent runs already hold the aggregates)."""
    out = {}
    for protocol, rows in abl.items():
        for key, r in rows.items():
            for name in ("window_dMDE_m", "ci95_low", "ci95_high", "p_sign_flip",
                         "p_wilcoxon"):
                out[f"{protocol}/{key}/{name}"] = float(r[name])
            for m in ("dMDE", "dFDE"):
                out[f"{protocol}/{key}/{m}_mean"] = r[m]["mean"]
    return out


def _method_of_parent(kind: str, modality: str) -> str:
    """Prediction-folder id of a parent run (GRU parents carry the variant's label)."""
    from hapticguide.pipeline import tracking

    variant = {v.label: v.name for v in registry.variants()}.get(modality, modality)
    if kind == tracking.GRU_KIND:
        return variant
    if kind == tracking.GAUSSIAN_KIND:
        return gaussian_method(variant)
    return modality


def check_parents(metrics: Mapping[str, Any], params: Params,
                  rel_tol: float = 1e-6) -> dict[str, Any]:
    """Compare the MLflow parent runs' fold means with the files' (needs MLflow set up).

    Only the parents of the executions that made today's files count: those whose
    ``content_key`` (stage, params, input hashes) equals their stage's now, the newest
    when several commits ran the same content. A checked parent whose ``test_<M>_mean``
    differs from the report's value was updated by a run whose predictions are no longer
    on disk (or vice versa): the UI and the tables disagree. Returns
    ``{"<protocol>/<method>": {"run_id", "agrees"}}`` for the methods both have.
    """
    from mlflow.tracking import MlflowClient

    from hapticguide.pipeline import tracking

    client = MlflowClient()
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    if exp is None:
        return {}
    runs = client.search_runs([exp.experiment_id], "tags.role = 'parent'",
                              order_by=["attributes.start_time DESC"])
    current = tracking.current_content_keys(params, (r.data.tags.get("stage", "") for r in runs))
    out: dict[str, Any] = {}
    for run in runs:
        t = run.data.tags
        if current.get(t.get("stage", "")) != t.get("content_key"):
            continue
        protocol = t.get("protocol", "")
        method = _method_of_parent(t.get("kind", ""), t.get("modality", ""))
        ours = metrics.get(protocol, {}).get(method)
        key = f"{protocol}/{method}"
        if ours is None or protocol in SUMMARY_KEYS or key in out:
            continue
        theirs = {m: run.data.metrics.get(f"test_{m}_mean") for m in METRIC_NAMES}
        if any(v is None for v in theirs.values()):
            continue
        agrees = all(math.isclose(theirs[m], ours[m]["mean"], rel_tol=rel_tol, abs_tol=1e-12)
                     for m in METRIC_NAMES)
        out[key] = {"run_id": run.info.run_id, "agrees": agrees}
    return out


def annotate_parents(parents: Mapping[str, Mapping[str, Any]], metrics: Mapping[str, Any],
                     abl: Mapping[str, Mapping[str, Any]]) -> None:
    """Put the seed SD and the ablation verdicts on the parent runs, so the UI's run
    comparison shows them beside the fold means: metric ``test_MDE_seed_sd`` (when
    measured), tags ``verdict_vs_<A>`` and metrics ``dMDE_vs_<A>`` for each comparison
    whose B is the parent's method."""
    from mlflow.entities import Metric, RunTag
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    for key, parent in parents.items():
        protocol, method = key.split("/", 1)
        run_metrics, tags = [], []
        sd = metrics[protocol][method]["MDE"].get("seed_sd")
        if sd is not None:
            run_metrics.append(Metric("test_MDE_seed_sd", float(sd), 0, 0))
        for name, r in abl.get(protocol, {}).items():
            b, a = name.split("_vs_")
            if b == method:
                tags.append(RunTag(f"verdict_vs_{a}", r["verdict"]))
                run_metrics.append(Metric(f"dMDE_vs_{a}", float(r["window_dMDE_m"]), 0, 0))
        if run_metrics or tags:
            client.log_batch(parent["run_id"], metrics=run_metrics, tags=tags)


def log_report(params: Params, out_dir: Path | str, metrics_json: Mapping[str, Any],
               files: Sequence[Path], pred_files: Sequence[Path]) -> dict[str, Any]:
    """Put the report into the store where it lacks it: the seed SDs and verdicts on the
    current parents (:func:`check_parents`, :func:`annotate_parents`; a parent tagged
    ``report`` with the report stage's content key has them) and the report run (tags
    ``role=report`` and the stage's identity; metrics: the ablation; artifacts: ``files``),
    unless one with the stage's content key is there. Returns ``{"run_id", "parents"}``.
    """
    import mlflow

    from hapticguide.pipeline import tracking
    exp = tracking.setup()
    ident = tracking.identity("report", params)
    client = tracking.MlflowClient()
    abl = metrics_json["ablation"]
    parents = check_parents(metrics_json, params)
    fresh = {k: p for k, p in parents.items()
             if client.get_run(p["run_id"]).data.tags.get(REPORT_TAG) != ident.content_key}
    annotate_parents(fresh, metrics_json, abl)
    for p in fresh.values():
        client.set_tag(p["run_id"], REPORT_TAG, ident.content_key)
    found = client.search_runs([exp], filter_string=(
        f"tags.role = 'report' and tags.content_key = '{ident.content_key}'"), max_results=1)
    if found:
        return {"run_id": found[0].info.run_id, "parents": parents}
    out = Path(out_dir)
    tags = {"role": "report", **ident.tags(), "predictions_sha256": _digest(pred_files)}
    with mlflow.start_run(run_name="report", tags=tags) as run:
        mlflow.log_params({"predictions_dir": params.train.predictions_dir,
                           "windows_dir": params.windows.out_dir,
                           "prediction_files": len(pred_files), "seed": SEED,
                           "n_perm": N_PERM, "n_boot": N_BOOT, "alpha": ALPHA})
        mlflow.log_metrics({**_flat_metrics(abl), "parents_checked": len(parents),
                            "parents_disagreeing": sum(not p["agrees"]
                                                       for p in parents.values())})
        for f in files:
            rel = Path(f).relative_to(out).parent
            mlflow.log_artifact(str(f), artifact_path="report" if str(rel) == "."
                                else f"report/{rel.as_posix()}")
        return {"run_id": run.info.run_id, "parents": parents}


def run_report(params: Params, out_dir: Path | str = "reports", *, track: bool = True,
               predictions_dir: Path | str | None = None,
               windows_dir: Path | str | None = None,
               trajectories: bool = True) -> dict[str, Any]:
    """The ``report`` DVC stage; returns a summary.

    Reads every prediction file under ``predictions_dir`` (default
    ``params.train.predictions_dir``) and writes the files of the module docstring under
    ``out_dir``. Trajectory figures need the window shards (``windows_dir``, default
    ``params.windows.out_dir``); they are skipped, with a note in the summary, when the
    shards are absent or ``trajectories`` is false. ``track`` logs one MLflow run (tags
    ``role=report``, ``stage=report``, ``git_commit``) with the ablation as metrics and
    every written file as an artifact, and checks the parent runs' fold means against the
    files (:func:`check_parents`; ``summary["parents"]``, metric ``parents_disagreeing``).

    Summary: ``{"metrics": <metrics.json>, "files": [...], "trajectories": {protocol:
    {"fold", "methods", "windows"}}, "skipped": [...], "run_id": str | None, ...}``.
    """
    root = Path(predictions_dir or params.train.predictions_dir)
    wdir = Path(windows_dir or params.windows.out_dir)
    out = Path(out_dir)
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    # no figure of an earlier run lingers
    remove_stale(plots, ["horizon_*", "trajectories_*", "coverage_*", "replica_spread.png"])

    pred_files = prediction_files(root)
    evals = evaluate_predictions(root)
    metrics = aggregate(evals)
    abl = ablation(evals)
    metrics_json = {**metrics, "ablation": abl}
    files: list[Path] = []

    def write(path: Path, text: str) -> None:
        atomic_write_text(path, text)
        files.append(path)

    write(out / "metrics_per_fold.csv", per_fold_frame(evals).to_csv(index=False))
    sources = data_sources(wdir)
    for protocol, (name, _, _) in TABLES.items():
        write(out / name, table_markdown(protocol, metrics, root, sources))
    write(out / "ablation.md", ablation_markdown(abl))
    ratio_rows = ratios(metrics, PAPER_TABLES)
    metrics_json["ratios"] = ratio_rows
    write(out / "ratios.md", ratios_markdown(ratio_rows, source_note(sources)))
    write(out / "unseen_participants.md",
          participants_markdown(participant_rows(evals.get("unseen", {})), labels()))
    write(out / "metrics.json", json.dumps(metrics_json, indent=2) + "\n")
    spread = summarize_uncertainty(evals)
    spread_files = spread_predictions(root)
    truth = summarize_replicas(spread_files, simulator_futures(params))
    shots = (summarize_shots(spread_files, params.adapt.shots) if "unseen" in evals
             else {"shots": params.adapt.shots, "methods": {}})
    write(out / "uncertainty.md", "\n".join([uncertainty_markdown(spread),
                                             *shots_markdown(shots),
                                             *replica_markdown(truth)]))
    write(out / "uncertainty.json", json.dumps(
        {"protocols": spread, "shots": shots, "truth": truth}, indent=2) + "\n")
    for protocol, s in spread.items():
        if s["methods"]:
            plot_coverage(protocol, s, plots / f"coverage_{protocol}.png")
            files.append(plots / f"coverage_{protocol}.png")
    if any(s["methods"] for s in truth.values()):
        plot_replica_spread(truth, plots / "replica_spread.png")
        files.append(plots / "replica_spread.png")
    skipped: list[str] = []
    cal = Path(params.calibration.report_json)
    if cal.is_file():
        write(out / "sim_calibration.md",
              calibration_markdown(json.loads(cal.read_text()), abl))
    else:
        skipped.append(f"sim_calibration.md: no calibration figures at {cal}")

    traj: dict[str, Any] = {}
    for protocol, pe in evals.items():
        long = horizon_frame(pe)
        write(plots / f"horizon_{protocol}.csv", long.to_csv(index=False))
        for value in ("DE_m", "AE_deg"):
            write(plots / f"horizon_{protocol}_{value}.csv",
                  horizon_wide(long, value).to_csv(index=False))
        tick_s = float(np.median([ev.tick_s for folds in pe.values()
                                  for ev in folds.values()]))
        plot_horizon(long, protocol, tick_s, plots / f"horizon_{protocol}.png")
        files.append(plots / f"horizon_{protocol}.png")
        if not trajectories:
            skipped.append(f"trajectories_{protocol}.png: disabled")
        elif not (wdir / "manifest.json").is_file():
            skipped.append(f"trajectories_{protocol}.png: no window shards under {wdir}")
        else:
            path = plots / f"trajectories_{protocol}.png"
            try:
                traj[protocol] = plot_trajectories(protocol, pe, wdir, path)
                files.append(path)
            except NothingToPlotError as err:
                skipped.append(f"trajectories_{protocol}.png: {err}")

    summary: dict[str, Any] = {"metrics": metrics_json, "files": [str(f) for f in files],
                               "prediction_files": [str(f) for f in pred_files],
                               "predictions_dir": str(root), "windows_dir": str(wdir),
                               "trajectories": traj, "skipped": skipped, "run_id": None,
                               "parents": {}}
    if track:
        summary.update(log_report(params, out, metrics_json, files, pred_files))
    return summary
