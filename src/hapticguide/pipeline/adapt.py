"""The ``adapt`` stage: few-shot adaptation to each held-out participant of ``unseen``.

For every unseen fold (one held-out participant) and every trained seed of each variant in
``adapt.modalities``:

* The participant's sessions are put in recording order. The first ``k`` are adaptation
  data (``k`` from ``adapt.shots``). The sessions after the largest ``k`` are the
  evaluation set, the same for every ``k`` and every method, so the rows of the report
  compare like with like. Adaptation and evaluation sessions never overlap. The early
  stopping of the adaptation is validated on the last ``adapt.val_fraction`` (in time) of
  each adaptation session; windows that straddle that cut are used for neither part.
* Methods (:mod:`hapticguide.models.adaptation`): ``none`` (the unseen model as trained),
  ``finetune_head`` / ``finetune_last`` / ``finetune_all`` (which weights adapt), and
  ``reptile`` (a start meta-learned on the fold's training participants, then all weights
  adapted). The upper reference ``seen`` is the error of the ``seen`` protocol's models on
  the same windows: each evaluation session is a test session of one seen fold, whose
  models trained on other sessions of this participant.
* The fold's normalizer (fitted on the training participants) is never refitted.
* Every adaptation of the stage runs in two stacked networks: the Reptile starts of every
  (participant, seed), then every fine-tuning (participant, seed, k, method) at once
  (:func:`~hapticguide.models.adaptation.reptile_stack`,
  :func:`~hapticguide.models.adaptation.finetune_stack`, tested equal to adapting each
  model alone).

One stage per variant (``adapt@R``). Outputs: prediction files
``<adapt.out_dir>/<variant>/unseen/<variant>-<method>[-k<k>]/fold-<f>-seed-<s>.parquet``
(the format of ``data/predictions``, data/README.md) and, under ``adapt.report_dir``,
``<variant>.md``, ``<variant>.json`` (DVC metric) and ``<variant>.png``
(:mod:`hapticguide.evaluation.adapt_report`); one MLflow parent per (variant, method, k) with a run
per held-out participant.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm import tqdm

from hapticguide.config import Params
from hapticguide.data.fold_inputs import FoldData, FoldSetup
from hapticguide.data.fold_inputs import prepare_fold as prepare_train_fold
from hapticguide.data.predictions import (
    Predictions,
    prediction_path,
    predictions_of,
    read_predictions,
    write_predictions,
)
from hapticguide.data.windows import WindowArrays, evaluation_windows
from hapticguide.io import remove_stale
from hapticguide.models.adaptation import CPU, finetune_stack, holdout_split, reptile_stack
from hapticguide.models.fold_model import checkpoint_path, model_seed, predict_world
from hapticguide.models.gru import ResidualGRU, load_gru
from hapticguide.models.stacked_training import deterministic_kernels

if TYPE_CHECKING:
    from hapticguide.data.folds import Fold

PROTOCOL = "unseen"
LAYERS = {"finetune_head": "head", "finetune_last": "last", "finetune_all": "all",
          "reptile": "all"}


def method_id(variant: str, method: str, k: int | None = None) -> str:
    """Prediction-folder name: ``R-none``, ``R-seen``, ``R-finetune_all-k2``."""
    return f"{variant}-{method}" if k is None else f"{variant}-{method}-k{k}"


def recording_order(wa: WindowArrays, sessions: Sequence[str]) -> list[str]:
    """``sessions`` (ids ``participant/session``) by the time of their first window."""
    ids = wa.session_id
    first = {s: int(wa.start_t_ns[ids == s].min()) for s in sessions if (ids == s).any()}
    return sorted(first, key=lambda s: (first[s], s))


def split_sessions(order: Sequence[str], shots: Sequence[int], participant: str
                   ) -> tuple[dict[int, list[str]], list[str]]:
    """Adaptation sessions per ``k`` and the evaluation sessions of one participant."""
    largest = max(shots)
    if largest >= len(order):
        raise ValueError(f"adapt.shots: participant {participant} has {len(order)} sessions "
                         f"with windows; k = {largest} leaves none to evaluate on (lower "
                         "adapt.shots or record more sessions)")
    return {k: list(order[:k]) for k in shots}, list(order[largest:])


def adaptation_split(wa: WindowArrays, sessions: Sequence[str],
                     val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Masks over ``wa`` of the adaptation (train) and validation windows of ``sessions``:
    :func:`hapticguide.models.adaptation.holdout_split` of each session."""
    train = np.zeros(len(wa), bool)
    val = np.zeros(len(wa), bool)
    ids = wa.session_id
    for s in sessions:
        rows = np.flatnonzero(ids == s)
        tr, va = holdout_split(wa.start_t_ns[rows], wa.t_ns[rows, -1], val_fraction)
        train[rows[tr]] = True
        val[rows[va]] = True
    return train, val


def reptile_tasks(wa: WindowArrays, fold: Fold, setup: FoldSetup,
                  task_sessions: int) -> list[FoldData]:
    """Training participants' windows, ``task_sessions`` consecutive sessions a task."""
    ok = setup.usable
    by_participant: dict[str, list[str]] = {}
    for s in fold.train:
        by_participant.setdefault(s.split("/")[0], []).append(s)
    tasks = []
    for sessions in by_participant.values():
        order = recording_order(wa, sessions)
        for i in range(0, max(len(order) - task_sessions + 1, 1)):
            mask = wa.in_sessions(order[i:i + task_sessions]) & ok
            if mask.any():
                tasks.append(setup.subset(wa, mask))
    return tasks


def _predictions(d: FoldData, model, setup: FoldSetup, fold: int, method: str,
                 seed: int) -> Predictions:
    return predictions_of(d.windows, predict_world(model, d, setup.norm, torch.device("cpu")),
                          PROTOCOL, fold, method, seed)


def seen_reference(params: Params, variant: str, fold: int, evaluation: FoldData,
                   seeds: Sequence[int]) -> list[Predictions]:
    """The seen protocol's predictions of the evaluation windows, one per seed.

    Raises when the seen prediction files do not hold every evaluation window (the train
    stage of the seen protocol is stale or was not run)."""
    w = evaluation.windows
    keys = list(zip(w.participant, w.session, w.start_t_ns.tolist(), strict=True))
    where = {key: i for i, key in enumerate(keys)}
    root = Path(params.train.predictions_dir) / "seen" / variant
    out = []
    for seed in seeds:
        pred = np.full((len(keys), *w.human_world[:, w.obs_steps:].shape[1:]), np.nan)
        for path in sorted(root.glob(f"fold-*-seed-{seed}.parquet")):
            p = read_predictions(path)
            for i, key in enumerate(zip(p.participant, p.session, p.start_t_ns.tolist(),
                                        strict=True)):
                j = where.get(key)
                if j is not None:
                    pred[j] = p.pred[i]
        if np.isnan(pred).any():
            missing = int(np.isnan(pred).any(axis=(1, 2)).sum())
            raise ValueError(f"{root}: the seen predictions of seed {seed} lack {missing} of "
                             f"the {len(keys)} evaluation windows of unseen fold {fold} "
                             "(run the train stage of the seen protocol)")
        out.append(predictions_of(w, pred, PROTOCOL, fold, method_id(variant, "seen"), seed))
    return out


@dataclass
class FoldAdaptation:
    """One held-out participant's data and trained models, ready to adapt."""

    fold: int
    participant: str
    setup: FoldSetup
    test: FoldData  # evaluation windows (sessions after the largest k)
    splits: dict[int, tuple[FoldData, FoldData]]  # k -> (adaptation, validation) windows
    tasks: list[FoldData]  # Reptile tasks from the training participants
    models: dict[int, ResidualGRU]  # seed -> the unseen model


def prepare_fold(params: Params, variant: str, fold: Fold, wa: WindowArrays) -> FoldAdaptation:
    """Split one held-out participant's windows and load its models; writes the ``seen`` and
    ``none`` reference predictions of the evaluation windows."""
    ap, k_fold = params.adapt, fold.fold
    participant = fold.participant
    setup = prepare_train_fold(params, PROTOCOL, variant, fold, wa)
    ok = setup.usable
    order = recording_order(wa, fold.test)
    adapt_sessions, eval_sessions = split_sessions(order, ap.shots, participant)
    test = setup.subset(wa, evaluation_windows(wa, fold) & wa.in_sessions(eval_sessions))
    root = Path(ap.out_dir) / variant
    seeds = params.train.seed_list
    for ref in seen_reference(params, variant, k_fold, test, seeds):
        write_predictions(ref, root)
    tasks = (reptile_tasks(wa, fold, setup, ap.reptile.task_sessions)
             if "reptile" in ap.methods else [])
    splits = {}
    for k, sessions in adapt_sessions.items():
        tr, va = adaptation_split(wa, sessions, ap.val_fraction)
        splits[k] = (setup.subset(wa, tr & ok), setup.subset(wa, va & ok))
    models = {}
    for seed in seeds:
        models[seed] = load_gru(checkpoint_path(params, PROTOCOL, variant, k_fold, seed))[0]
        write_predictions(_predictions(test, models[seed], setup, k_fold,
                                       method_id(variant, "none"), seed), root)
    return FoldAdaptation(k_fold, participant, setup, test, splits, tasks, models)


def adapt_all(params: Params, variant: str, folds: Sequence[FoldAdaptation],
              on_step: Callable[[], None] | None = None) -> list[dict[str, Any]]:
    """Every method, k and seed of every held-out participant, as two stacked networks
    (the Reptile starts, then every fine-tuning); writes the prediction files and returns
    one record per adapted model (method, k, seed, best step, losses)."""
    ap = params.adapt
    pairs = [(f, seed) for f in folds for seed in f.models]
    starts: dict[tuple[int, int], ResidualGRU] = {}
    if "reptile" in ap.methods:
        r = ap.reptile
        metas = reptile_stack([f.models[seed] for f, seed in pairs], [f.tasks for f, _ in pairs],
                              [model_seed(seed, f.fold) for f, seed in pairs],
                              iterations=r.iterations, inner_steps=r.inner_steps,
                              meta_lr=r.meta_lr, lr=ap.lr, batch_size=ap.batch_size,
                              grad_clip=params.train.grad_clip, on_step=on_step)
        starts = {(f.fold, seed): m for (f, seed), m in zip(pairs, metas, strict=True)}
    runs = [(f, seed, k, method) for f, seed in pairs for k in f.splits for method in ap.methods]
    fits = finetune_stack(
        [starts[(f.fold, seed)] if method == "reptile" else f.models[seed]
         for f, seed, _, method in runs],
        [f.splits[k][0] for f, _, k, _ in runs], [f.splits[k][1] for f, _, k, _ in runs],
        [LAYERS[method] for *_, method in runs],
        [model_seed(seed, f.fold) + k for f, seed, k, _ in runs],
        max_steps=ap.max_steps, eval_every=ap.eval_every, lr=ap.lr, batch_size=ap.batch_size,
        grad_clip=params.train.grad_clip, on_step=on_step)
    root = Path(ap.out_dir) / variant
    records = []
    for (f, seed, k, method), fit in zip(runs, fits, strict=True):
        write_predictions(_predictions(f.test, fit.model, f.setup, f.fold,
                                       method_id(variant, method, k), seed), root)
        train, val = f.splits[k]
        records.append({"variant": variant, "fold": f.fold, "participant": f.participant,
                        "seed": seed, "method": method, "k": k, "best_step": fit.best_step,
                        "steps": fit.steps, "val_loss_start": fit.val_loss[0][1],
                        "val_loss_best": min(v for _, v in fit.val_loss),
                        "train_windows": len(train.target), "val_windows": len(val.target)})
    return records


def _remove_stale(root: Path, keep: set[Path]) -> list[str]:
    """Prediction files of methods, k or folds this run does not write."""
    return [str(f) for f in remove_stale(root, [f"{PROTOCOL}/*/fold-*.parquet"], keep)]


def _log_mlflow(params: Params, variant: str, records: list[dict], summary: dict,
                seconds: float) -> None:
    """One parent per (variant, method, k), a run per held-out participant (seed means)."""
    from hapticguide.pipeline import tracking
    ident = tracking.identity(f"adapt@{variant}", params)
    for v, rows in summary.items():
        for row in rows:
            if row["method"] in ("none", "seen"):
                continue
            name = method_id(v, row["method"], row["k"])
            parent = tracking.parent_run("adapt", PROTOCOL, name, ident)
            for fold_name, mde in row["MDE_per_participant"].items():
                mine = [r for r in records if r["variant"] == v and r["method"] == row["method"]
                        and r["k"] == row["k"] and r["participant"] == fold_name]
                fold = mine[0]["fold"]
                run_params = {"method": row["method"], "shots": row["k"], "variant": v,
                              "participant": fold_name, **params.adapt.model_dump(
                                  exclude={"modalities", "shots", "methods", "reptile",
                                           "out_dir", "report_dir"}),
                              "train_windows": mine[0]["train_windows"],
                              "val_windows": mine[0]["val_windows"]}
                with tracking.fold_run(parent, "adapt", PROTOCOL, name, fold, ident,
                                       run_params):
                    import mlflow

                    mlflow.set_tags({"method": row["method"], "shots": str(row["k"])})
                    mlflow.log_metrics({
                        "test_MDE": mde,
                        "best_step": float(np.mean([r["best_step"] for r in mine]))})
            tracking.update_parent(parent, ["test_MDE"])
            client = tracking.MlflowClient()
            client.log_metric(parent, "pooled_MDE", row["MDE"])
            if row["gap_closure"]["value"] is not None:
                client.log_metric(parent, "gap_closure", row["gap_closure"]["value"])
            client.log_metric(parent, "stage_seconds", seconds)
            client.set_tag(parent, "verdict_vs_none", row["vs_none"]["verdict"])


def run_adapt_stage(params: Params, variant: str, *, track: bool = True,
                    progress: bool = True) -> dict[str, Any]:
    """The ``adapt@<variant>`` DVC stage (module docstring); returns the report summary, the
    records of every adapted model and the wall time."""
    from hapticguide.data.folds import iter_folds, load_folds
    from hapticguide.data.windows import load_windows, window_arrays
    from hapticguide.evaluation.adapt_report import summarize_adaptation, write_adaptation_report

    start = time.perf_counter()
    ap = params.adapt
    if variant not in ap.modalities:
        raise ValueError(f"variant {variant!r} is not in adapt.modalities {ap.modalities}")
    if track:
        from hapticguide.pipeline import tracking
        tracking.setup()  # an unreachable store fails now, not after the adaptation
    torch.set_num_threads(params.train.threads)
    deterministic_kernels(CPU)  # adaptation runs on the CPU
    folds = list(iter_folds(load_folds(params.folds.out), PROTOCOL))
    if not folds:
        raise ValueError(f"{params.folds.out} has no {PROTOCOL} folds to adapt to")
    wa = window_arrays(load_windows(params.windows.out_dir))
    seeds = params.train.seed_list
    prepared = [prepare_fold(params, variant, f, wa)
                for f in tqdm(folds, desc=f"adapt@{variant} data", unit="fold",
                              disable=not progress)]
    steps = ap.max_steps + (ap.reptile.iterations * ap.reptile.inner_steps
                            if "reptile" in ap.methods else 0)
    with tqdm(total=steps, desc=f"adapt@{variant}", unit="step", disable=not progress) as bar:
        records = adapt_all(params, variant, prepared, on_step=lambda: bar.update(1))
    root = Path(ap.out_dir) / variant
    keep = {prediction_path(root, PROTOCOL, method_id(variant, m, k), f.fold, s)
            for f in folds for s in seeds
            for m, k in [("none", None), ("seen", None)]
            + [(m, k) for m in ap.methods for k in ap.shots]}
    removed = _remove_stale(root, keep)
    summary = summarize_adaptation(root, [variant], list(ap.shots), list(ap.methods))
    files = write_adaptation_report(summary, Path(ap.report_dir), variant, list(ap.shots))
    seconds = time.perf_counter() - start
    if track:
        _log_mlflow(params, variant, records, summary, seconds)
    return {"summary": summary, "records": records, "files": [str(f) for f in files],
            "removed": removed, "seconds": seconds,
            "seconds_per_adaptation": seconds / max(len(records), 1)}
