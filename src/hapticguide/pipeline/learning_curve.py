"""Learning curve: every GRU variant retrained at several data sizes.

``hapticguide learning-curve --sizes 2 4 8 16`` runs the whole pipeline of one protocol
(simulate, sync, windows, VAE, latents, baselines, every ``train.modalities`` variant) once
per size, with ``sim.sessions_per_participant`` set to that size and every other parameter
as in ``params.yaml``; each size lives in its own folder ``<work>/sessions-<n>/`` (a
params file and the same data layout as the main pipeline), so nothing of the default
``dvc repro`` is touched. Every size refits its own normalizers, VAEs and models on its own
training sessions and is scored on its own test folds, exactly like the main pipeline.

It is not a DVC stage because it reruns the pipeline itself; a size whose folder holds a
finished run with the same parameters is reused, so adding a size costs only that size.
Raw MCAP files are deleted after sync (``keep_raw=False``) to bound the disk use
(about 30 MiB per simulated session). MLflow runs go to the work folder's own store
(``<work>/mlflow.db``) unless ``MLFLOW_TRACKING_URI`` is set, so the curve's parents do not
mix with the main run's.

Outputs (``out_dir``, default ``reports/learning_curve/``):

``learning_curve.csv``
    One row per (size, method): ``sessions_per_participant, method, folds, seeds,
    train_windows`` (mean per fold), ``MDE, MDE_fold_std, MDE_seed_sd, FDE, FDE_fold_std,
    FDE_seed_sd`` (m; fold mean of the seed-mean fold metric, its std over folds, the seed
    SD as in ``reports/metrics.json``), ``rank`` (1 = lowest MDE among the GRU variants).
``learning_curve.md``
    The table, the ablation verdicts against R per size (the report's rule: session-level
    test and |Δ| > 2 seed SD) and the size from which the ranking no longer changes.
``learning_curve.png``
    MDE (and FDE) against sessions per participant, one line per variant, band ± seed SD.
``learning_curve.json``
    Sizes, wall time of each size and in total, the ranking per size, the stable size.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from hapticguide import registry
from hapticguide.config import Params, parse_params
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.evaluation.plots import log2_axis, paired_errorbar
from hapticguide.evaluation.report import (
    BASELINE,
    R,
    aggregate,
    colors,
    evaluate_predictions,
    label,
    plot_names,
    variants,
)
from hapticguide.evaluation.verdicts import ablation
from hapticguide.io import atomic_write_json, atomic_write_text
from hapticguide.pipeline import tracking
from hapticguide.pipeline.baselines import run_baselines
from hapticguide.pipeline.depth_latents import run_latents_stage, run_vae_stage
from hapticguide.pipeline.sync import run_sync
from hapticguide.pipeline.train import run_train_stage
from hapticguide.pipeline.windows import run_windows_stage
from hapticguide.sim.simulate import run_simulation

PROTOCOLS = ("seen", "unseen")
DONE = "done.json"
VS_R = f"_vs_{R}"  #: the suffix of an ablation key against R


def size_params(base: Params, sessions: int, root: Path) -> Params:
    """``base`` with ``sessions`` sessions per participant and every path under ``root``."""
    if sessions < 1:
        raise ValueError(f"learning-curve size {sessions}: sessions per participant must be "
                         "at least 1")
    data = base.model_dump(mode="json")
    raw = str(root / "raw")
    data["sim"].update(sessions_per_participant=sessions, out_dir=raw)
    data["calibration"].update(report_json=str(root / "sim_calibration.json"),
                               truth_file=str(root / "sim_truth.parquet"))
    data["ingest"].update(raw_dir=raw, out_dir=str(root / "synced"),
                          report=str(root / "sync.json"))
    data["windows"].update(synced_dir=str(root / "synced"), out_dir=str(root / "windows"))
    data["folds"].update(out=str(root / "folds.json"), norm_dir=str(root / "norm"))
    data["vae"].update(models_dir=str(root / "models" / "vae"),
                       latents_dir=str(root / "latents"))
    data["train"].update(models_dir=str(root / "models" / "gru"),
                         predictions_dir=str(root / "predictions"),
                         report_dir=str(root / "training"))
    return parse_params(data, f"params.yaml with {sessions} sessions per participant")


#: the sections a size's pipeline reads (a change elsewhere does not invalidate a size)
PIPELINE_SECTIONS = ("sim", "ingest", "windows", "folds", "vae", "train", "baselines",
                     "ridge", "calibration")


def params_digest(params: Params) -> str:
    text = json.dumps(params.model_dump(mode="json", include=set(PIPELINE_SECTIONS)),
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def pipeline_steps(params: Params, protocol: str) -> list[tuple[str, Callable[[], Any]]]:
    """The stages of ``dvc.yaml`` for one protocol, in order, as (name, call)."""
    steps: list[tuple[str, Callable[[], Any]]] = [
        ("simulate", lambda: run_simulation(params)),
        ("sync", lambda: run_sync(params.ingest)),
        ("windows", lambda: run_windows_stage(params)),
    ]
    if any(registry.variant(m).frames is not None for m in params.train.modalities):
        steps += [("vae", lambda: run_vae_stage(params, protocol)),
                  ("latents", lambda: run_latents_stage(params, protocol))]
    steps.append(("baselines", lambda: run_baselines(params, protocol, methods=[BASELINE])))
    # the point models only: the curve ranks the variants by the mean path's MDE
    steps.append(("train", lambda: run_train_stage(params, protocol, gaussian=False)))
    return steps


def run_size(params: Params, protocol: str, root: Path, *, keep_raw: bool = False) -> dict:
    """Run (or reuse) the pipeline of one size; returns its ``done.json`` record."""
    digest = params_digest(params)
    done = root / DONE
    if done.is_file():
        record = json.loads(done.read_text())
        if record.get("params_digest") == digest and record.get("protocol") == protocol:
            print(f"learning curve: reusing {root} (same parameters)")
            return record
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    (root / "params.yaml").write_text(yaml.safe_dump(params.model_dump(mode="json"),
                                                     sort_keys=False))
    seconds: dict[str, float] = {}
    for name, call in pipeline_steps(params, protocol):
        print(f"learning curve, {params.sim.sessions_per_participant} sessions per "
              f"participant: {name}", flush=True)
        start = time.perf_counter()
        call()
        seconds[name] = round(time.perf_counter() - start, 1)
        if name == "sync" and not keep_raw:
            shutil.rmtree(params.sim.out_dir)
    record = {"protocol": protocol, "params_digest": digest,
              "sessions_per_participant": params.sim.sessions_per_participant,
              "seconds": seconds, "wall_s": round(sum(seconds.values()), 1)}
    atomic_write_json(record, done)
    return record


def train_windows(params: Params, protocol: str) -> float:
    """Mean number of training windows per fold (an x axis comparable across data sets)."""
    counts = [f.windows["train"] for f in iter_folds(load_folds(params.folds.out), protocol)]
    return sum(counts) / len(counts)


def size_rows(params: Params, protocol: str) -> tuple[list[dict], dict[str, Any]]:
    """Table rows of one size and its ablation against R (the report's functions)."""
    evals = {protocol: evaluate_predictions(params.train.predictions_dir)[protocol]}
    metrics = aggregate(evals)[protocol]
    n = params.sim.sessions_per_participant
    tw = train_windows(params, protocol)
    gru = sorted(params.train.modalities, key=lambda m: metrics[m]["MDE"]["mean"])
    rows = []
    for method, m in metrics.items():
        row: dict[str, Any] = {"sessions_per_participant": n, "method": method,
                               "folds": m["folds"], "seeds": m["seeds"],
                               "train_windows": round(tw, 1)}
        for key in ("MDE", "FDE"):
            row.update({key: m[key]["mean"], f"{key}_fold_std": m[key]["std"],
                        f"{key}_seed_sd": m[key]["seed_sd"]})
        row["rank"] = gru.index(method) + 1 if method in gru else None
        rows.append(row)
    abl = {k: v for k, v in ablation(evals)[protocol].items() if k.endswith(VS_R)}
    return rows, abl


def stable_size(rankings: Sequence[tuple[int, Sequence[str]]]) -> int | None:
    """Smallest size from which the variants' order is the same at every larger size
    (``None`` when only the largest size has it: not shown)."""
    for i, (size, order) in enumerate(rankings[:-1]):
        if all(list(o) == list(order) for _, o in rankings[i:]):
            return size
    return None


def run_learning_curve(base: Params, sizes: Sequence[int], work: Path | str,
                       out_dir: Path | str, *, protocol: str = "seen",
                       keep_raw: bool = False) -> dict[str, Any]:
    """Every size's pipeline, then the table, the figure and the summary under ``out_dir``."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"learning curve: unknown protocol {protocol!r}; have {PROTOCOLS}")
    sizes = sorted(set(sizes))
    if len(sizes) < 2:
        raise ValueError("learning curve: give at least two sizes (--sizes)")
    if protocol == "seen" and sizes[0] < base.folds.seen_folds:
        raise ValueError(f"learning curve: size {sizes[0]} is below folds.seen_folds = "
                         f"{base.folds.seen_folds}; the seen protocol tests every participant "
                         "in every fold, so each size needs at least that many sessions")
    work, out_dir = Path(work).resolve(), Path(out_dir)
    work.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    records, rows, ablations, rankings = [], [], {}, []
    with own_tracking_store(work):
        for n in sizes:
            params = size_params(base, n, work / f"sessions-{n}")
            records.append(run_size(params, protocol, work / f"sessions-{n}",
                                    keep_raw=keep_raw))
            size_table, abl = size_rows(params, protocol)
            rows += size_table
            ablations[n] = abl
            gru = sorted((r for r in size_table if r["rank"]), key=lambda r: r["rank"])
            rankings.append((n, [r["method"] for r in gru]))
    frame = pd.DataFrame(rows).astype({"rank": "Int64"})
    stable = stable_size(rankings)
    summary = {"protocol": protocol, "sizes": sizes, "seeds": base.train.seed_list,
               "wall_s_per_size": {r["sessions_per_participant"]: r["wall_s"]
                                   for r in records},
               "wall_s_pipelines": round(sum(r["wall_s"] for r in records), 1),
               "wall_s_this_call": round(time.perf_counter() - start, 1),
               "ranking": {n: order for n, order in rankings}, "stable_from": stable,
               f"verdicts{VS_R}": {n: {k: v["verdict"] for k, v in abl.items()}
                                   for n, abl in ablations.items()}}
    write_outputs(frame, ablations, summary, out_dir)
    return summary


@contextmanager
def own_tracking_store(work: Path) -> Iterator[None]:
    """MLflow to ``<work>/mlflow.db`` (artifacts under ``<work>/mlruns``) while the curve
    runs, unless the user set ``MLFLOW_TRACKING_URI``."""
    if os.environ.get("MLFLOW_TRACKING_URI"):
        yield
        return
    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{work / 'mlflow.db'}"
    try:
        client = tracking.MlflowClient(tracking.tracking_uri())
        if client.get_experiment_by_name(tracking.EXPERIMENT) is None:
            client.create_experiment(tracking.EXPERIMENT, tags=tracking.EXPERIMENT_KIND,
                                     artifact_location=(work / "mlruns").as_uri())
        yield
    finally:
        del os.environ["MLFLOW_TRACKING_URI"]


def _fmt(v: float | None, scale: float = 1000.0, digits: int = 1) -> str:
    return "—" if v is None else f"{v * scale:.{digits}f}"


def curve_markdown(frame: pd.DataFrame, ablations: dict[int, dict[str, Any]],
                   summary: dict[str, Any]) -> str:
    """``learning_curve.md``: table, verdicts against R per size, ranking stability."""
    methods = [m for m in (BASELINE, *variants()) if m in set(frame["method"])]
    head = ["sessions / participant", "train windows / fold",
            *(f"{label(m)} MDE [mm]" for m in methods)]
    per_size = ", ".join(f"{n}: {s / 60:.1f} min" for n, s in summary["wall_s_per_size"].items())
    lines = [f"# Learning curve ({summary['protocol']} protocol)", "",
             "Every variant retrained from the simulator up at each data size (sessions per "
             "participant), with the default parameters otherwise; each size has its own "
             f"folds, normalizers, VAEs and {len(summary['seeds'])} seeds per fold. Made by "
             "`hapticguide learning-curve` (README, \"Learning curve\"); wall time "
             f"{summary['wall_s_pipelines'] / 60:.0f} min on this machine "
             f"({per_size}).",
             "", "MDE in mm: mean over folds of the seed-mean fold MDE ± its std over folds "
             "(seed SD in brackets: how much retraining moves it). The wall times are those "
             "of the run that made this page (other jobs may have shared the machine).", "",
             "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for n, d in frame.groupby("sessions_per_participant", sort=True):
        d = d.set_index("method")
        cells = [str(n), f"{d['train_windows'].iloc[0]:.0f}"]
        for m in methods:
            r = d.loc[m]
            seed = "" if m == BASELINE else f" [{_fmt(r['MDE_seed_sd'], digits=2)}]"
            cells.append(f"{_fmt(r['MDE'])} ± {_fmt(r['MDE_fold_std'])}{seed}")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"## Variants against {label(R)}", "",
              f"Δ = variant - {label(R)}, mean per-window MDE difference on the same test "
              "windows; "
              "verdict by the report's rule (session-level sign-flip p < 0.05, bootstrap "
              "CI excluding 0, and |Δ| over twice the seed SD of Δ).", "",
              "| sessions / participant | comparison | Δ MDE [mm] | 95 % CI [mm] | p | "
              "seed SD [mm] | verdict |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for n, abl in ablations.items():
        for key, r in abl.items():
            b, a = key.split("_vs_")
            lines.append(f"| {n} | {label(b)} vs {label(a)} | {_fmt(r['window_dMDE_m'], digits=2)} "
                         f"| [{_fmt(r['ci95_low'], digits=2)}, {_fmt(r['ci95_high'], digits=2)}] "
                         f"| {r['p_sign_flip']:.2g} | {_fmt(r['seed_sd_dMDE_m'], digits=2)} "
                         f"| {r['verdict']} |")
    lines += ["", "## Ranking", "", "| sessions / participant | variants, lowest MDE first |",
              "| --- | --- |"]
    lines += [f"| {n} | {' < '.join(label(m) for m in order)} |"
              for n, order in summary["ranking"].items()]
    stable = summary["stable_from"]
    lines += ["", (f"The order of the variants is the same at every size from {stable} "
                   "sessions per participant on." if stable is not None else
                   "The order of the variants still changes between the two largest sizes: "
                   "these sizes do not settle it."),
              "Only the comparisons with a verdict other than \"no clear difference\" are "
              "differences the data resolve; an order among variants within twice their "
              "seed SD is noise.", "", "![learning curve](learning_curve.png)", ""]
    return "\n".join(lines)


def plot_curve(frame: pd.DataFrame, ablations: dict[int, dict[str, Any]], protocol: str,
               path: Path) -> None:
    """Left: each GRU variant's MDE against data size, band ± seed SD (the baseline, far
    above, is in the table). Right: each variant minus R on the same windows, paired 95 %
    CI: where the ranking question is decided."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    fig = Figure(figsize=(11, 4), layout="constrained")
    ax, dax = fig.subplots(1, 2)
    sizes = sorted(frame["sessions_per_participant"].unique())
    palette, names = colors(), plot_names()
    for method in variants():
        d = frame[frame["method"] == method].sort_values("sessions_per_participant")
        if d.empty:
            continue
        x = d["sessions_per_participant"].to_numpy()
        y = d["MDE"].to_numpy() * 1000
        sd = d["MDE_seed_sd"].fillna(0).to_numpy() * 1000
        (line,) = ax.plot(x, y, marker="o", label=names.get(method, method),
                          color=palette.get(method))
        ax.fill_between(x, y - sd, y + sd, color=line.get_color(), alpha=0.25, lw=0)
        key = f"{method}{VS_R}"
        if method != R and all(key in ablations[n] for n in sizes):
            paired_errorbar(dax, sizes, [ablations[n][key] for n in sizes],
                            color=line.get_color(),
                            label=f"{names.get(method, method)} - {label(R)}")
    dax.axhline(0, color=palette[R], ls="--", label=label(R))
    for a, what in ((ax, "MDE [mm] (band: ± seed SD)"),
                    (dax, f"MDE difference to {label(R)} [mm] (paired 95 % CI)")):
        log2_axis(a, sizes, "sessions per participant", what)
    fig.suptitle(f"{protocol}: test error of the GRU variants against data size")
    fig.savefig(path, dpi=120)


def write_outputs(frame: pd.DataFrame, ablations: dict[int, dict[str, Any]],
                  summary: dict[str, Any], out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "learning_curve.csv", frame.to_csv(index=False))
    atomic_write_text(out_dir / "learning_curve.md", curve_markdown(frame, ablations, summary))
    plot_curve(frame, ablations, summary["protocol"], out_dir / "learning_curve.png")
    atomic_write_json(summary, out_dir / "learning_curve.json")
