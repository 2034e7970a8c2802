"""The ``train`` stages: the residual GRU of a variant on every fold and seed of a protocol.

Per fold, the variant's normalized inputs (:mod:`hapticguide.data.fold_inputs`: only the
fold's training sessions reach its normalizers). Every (fold, seed) model is then trained
at once as one stacked network
(:mod:`hapticguide.models.stacked_training`): each on its fold's training sessions, with the loss
on the fold's *validation* sessions after every epoch, stopped when that loss has not
improved for ``train.patience`` epochs (at most ``train.max_epochs``), and its best epoch
kept (**our addition**: the paper trains a fixed 500 epochs and states no selection), with
the regularization of ``train`` (weight decay, dropout, input dropout and noise per state
group: :mod:`hapticguide.models.regularization`; all zero is the paper's training).
Each model predicts its fold's test windows
(:func:`hapticguide.data.windows.evaluation_windows`,
shared with the baselines so every method is scored on the same windows), written in
physical units to ``data/predictions/<protocol>/<modality>/fold-<k>-seed-<s>.parquet``.

Why every fold and seed runs inside one stage: they share one stacked network (the models
are small; one batched product for all of them costs far less than one per model), and
importing torch and mlflow costs seconds per process (``bench/results/train.json``). Why
one DVC stage per variant (``train@seen-RH``, :func:`train_stage`): a variant reruns only
when what it reads changes, so a new VAE retrains the depth variants and not R or R+H.
``hapticguide train <protocol>`` with several variants still stacks them all (a variant's
absent inputs are zero columns of the stack's state, so each model is what it would be
alone); each variant keeps its own stage identity, MLflow parent run, checkpoints,
prediction files and training summary.

Checkpoints (:func:`hapticguide.models.fold_model.checkpoint_path`) hold the state
dict, the model config and both normalizers as plain types, so
``torch.load(weights_only=True)`` opens them and a checkpoint is usable on new data alone
(:func:`hapticguide.models.gru.load_gru`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.fold_inputs import FoldSetup, data_inputs, prepare_fold
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.data.predictions import (
    Predictions,
    gaussian_method,
    prediction_path,
    predictions_of,
    write_predictions,
)
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.evaluation.training_curves import plot_training_curves
from hapticguide.evaluation.uncertainty import head_spread, residual_spread
from hapticguide.io import atomic_write_json, remove_stale
from hapticguide.models.fold_model import (
    checkpoint_path,
    model_seed,
    predict_gaussian,
    predict_world,
)
from hapticguide.models.frozen_head import fit_frozen_heads
from hapticguide.models.gru import GRUConfig, ResidualGRU, save_gru
from hapticguide.models.regularization import Regularization
from hapticguide.models.stacked_training import (
    Job,
    Trained,
    deterministic_kernels,
    settings_of,
    train_stack,
    with_patience,
)
from hapticguide.pipeline.stage_identity import train_stage

if TYPE_CHECKING:
    from hapticguide.pipeline.run_journal import RunSpec


def device_for(choice: str) -> torch.device:
    if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()):
        return torch.device("cuda")
    return torch.device("cpu")


def method_of(variant: str, gaussian: bool) -> str:
    """The method id (prediction folder, checkpoint folder) of a variant's GRU: the
    variant itself, or :func:`gaussian_method` with the Gaussian head."""
    return gaussian_method(variant) if gaussian else variant


def kind_of(gaussian: bool) -> str:
    """The MLflow ``kind`` tag of a GRU's runs (the registry registers ``gru`` only)."""
    from hapticguide.pipeline import tracking

    return tracking.GAUSSIAN_KIND if gaussian else tracking.GRU_KIND


def model_predictions(model: ResidualGRU, setup: FoldSetup, protocol: str, method: str,
                      seed: int) -> Predictions:
    """A trained model's test-window predictions with their spread: its Gaussian head's,
    or for a point model the Gaussian of its validation residuals; either way with the
    conformal factor fitted on the fold's validation windows."""
    cpu, val, test = torch.device("cpu"), setup.val, setup.test
    obs = test.windows.obs_steps
    v_true = val.windows.human_world[:, obs:]
    if model.gaussian:
        v_pred, v_cov, _ = predict_gaussian(model, val, setup.norm, cpu)
        pred, cov, yaw_sd = predict_gaussian(model, test, setup.norm, cpu)
        spread = head_spread(cov, yaw_sd, (v_pred, v_true, v_cov))
    else:
        pred = predict_world(model, test, setup.norm, cpu)
        v_pred = predict_world(model, val, setup.norm, cpu)
        spread = residual_spread((v_pred, v_true, val.windows.robot_window[:, obs:, 2]),
                                 test.windows.robot_window[:, obs:, 2])
    return predictions_of(test.windows, pred, protocol, setup.fold, method, seed, spread)


def finish_model(params: Params, protocol: str, modality: str, setup: FoldSetup, seed: int,
                 trained: Trained, dev: torch.device, gaussian: bool = False) -> RunSpec:
    """Predict with and save one trained (fold, seed) model; returns its MLflow fold run
    (:class:`RunSpec`: params, histories, the kept epoch, the checkpoint as the model). Its
    test metrics are the ``track`` stage's (from the prediction file)."""
    from hapticguide.pipeline.run_journal import RunSpec

    k, tp = setup.fold, params.train
    d_train, d_test = setup.train, setup.test
    method = method_of(modality, gaussian)
    run_params = {**tp.model_dump(exclude={"modalities", "seeds"}), "seed": seed,
                  "model_seed": model_seed(seed, k), "protocol": protocol,
                  "modality": registry.label(modality), "fold": k,
                  "objective": "nll" if gaussian else "mse",
                  "train_windows": len(d_train.target), "val_windows": len(setup.val.target),
                  "test_windows": len(d_test.target), "test_windows_excluded": setup.excluded,
                  "device": str(dev)}
    path = prediction_path(tp.predictions_dir, protocol, method, k, seed)
    model = ResidualGRU(d_train.robot.shape[-1], d_train.state.shape[-1], tp.hidden, gaussian)
    model.load_state_dict(trained.state_dict)
    obs = d_test.windows.obs_steps
    write_predictions(model_predictions(model, setup, protocol, method, seed),
                      tp.predictions_dir)
    info = {"best_epoch": trained.best_epoch, "stop_epoch": trained.stop_epoch,
            "best_val_loss": trained.best_val_loss}
    config = GRUConfig(modality=modality, n_robot=d_train.robot.shape[-1],
                       n_state=d_train.state.shape[-1], hidden=tp.hidden, obs_steps=obs,
                       pred_steps=d_test.windows.pred_steps, tick_hz=params.ingest.tick_hz,
                       groups=registry.variant(modality).groups, gaussian=gaussian)
    ckpt = checkpoint_path(params, protocol, method, k, seed)
    save_gru(ckpt, model, config, setup.norm,
             {**info, "stopped_by": trained.stopped_by, "protocol": protocol,
              "fold": k, "seed": seed, "model_seed": model_seed(seed, k)})
    return RunSpec(kind=kind_of(gaussian), protocol=protocol, modality=registry.label(modality),
                   fold=setup.entry, params=run_params,
                   inputs=data_inputs(params, protocol, modality), seed=seed,
                   predictions=path.as_posix(), tags={"stopped_by": trained.stopped_by},
                   curves={"train_loss": dict(enumerate(trained.train_loss)),
                           "val_loss": dict(enumerate(trained.val_loss))},
                   metrics=info, checkpoint=ckpt.as_posix(),
                   parent_metrics=["best_val_loss"])


def _outputs(params: Params, protocol: str, modality: str, fold: int,
             seed: int) -> tuple[Path, Path]:
    """The prediction file and checkpoint of one model."""
    return (prediction_path(params.train.predictions_dir, protocol, modality, fold, seed),
            checkpoint_path(params, protocol, modality, fold, seed))


def _remove_stale(params: Params, protocol: str, modality: str, keep: set[Path]) -> None:
    """Prediction files and checkpoints of folds or seeds this run does not write."""
    remove_stale(Path(params.train.predictions_dir, protocol, modality), ["fold-*.parquet"], keep)
    remove_stale(Path(params.train.models_dir, f"{protocol}-{modality}"), ["fold-*.pt"], keep)


def state_columns(variants: Sequence[str], widths: Mapping[str, int]
                  ) -> dict[str, tuple[int, ...]]:
    """Where each variant's state features sit in the state input of one stack of
    ``variants``: the groups any of them reads, in :func:`hapticguide.registry.groups`
    order (P first), each ``widths[group]`` columns wide."""
    groups = {v: registry.variant(v).groups for v in variants}
    used = [g for g in registry.groups() if any(g in groups[v] for v in variants)]
    offsets = dict(zip(used, np.cumsum([0] + [widths[g] for g in used]).tolist(),
                       strict=False))
    return {v: tuple(c for g in groups[v] for c in range(offsets[g], offsets[g] + widths[g]))
            for v in variants}


def regularization(tp, modality: str, widths: Mapping[str, int]) -> Regularization:
    """A variant's :class:`Regularization` from the ``train`` params: the per-group input
    dropout and noise spread over the group's state columns."""
    def per_column(values) -> tuple[float, ...]:
        return tuple(float(values[g]) for g in registry.variant(modality).groups
                     for _ in range(widths[g]))

    return Regularization(weight_decay=tp.weight_decay, dropout=tp.dropout,
                          state_dropout=per_column(tp.input_dropout),
                          state_noise=per_column(tp.input_noise))


def _epoch_counter(bar: tqdm, models: int) -> Callable[[int, int, int], None]:
    """A :func:`train_stack` ``on_epoch`` that advances ``bar``, shows who still trains and
    sets its total to the last epoch the stopping rule still allows (not the cap)."""
    def on_epoch(epoch: int, live: int, last: int) -> None:
        bar.total = last + 1
        bar.set_postfix_str(f"{live}/{models} models training", refresh=False)
        bar.update(1)
    return on_epoch


def run_train_stage(params: Params, protocol: str, modalities: Sequence[str] | None = None,
                    progress: bool = True,
                    gaussian: bool = True) -> dict[tuple[str, int, int], dict]:
    """Train every (variant, fold, seed) of ``protocol``: the point models as one stack,
    then the Gaussian-head models as another.

    ``modalities``: the variants to train (default: all of ``train.modalities``);
    ``gaussian=False``: the point models only (the learning curve's ranking). Returns
    each model's best and stop epoch, best validation loss and prediction file, keyed
    ``(method, fold, seed)`` (method: the variant, or :func:`gaussian_method` of it).
    """
    from hapticguide.pipeline import gru_models, run_journal, tracking
    tracking.setup()  # an unreachable store fails now, not after the training
    tp = params.train
    variants = list(tp.modalities if modalities is None else modalities)
    for modality in variants:
        if modality not in tp.modalities:
            raise ValueError(f"modality {modality!r} is not in train.modalities "
                             f"{tp.modalities}")
    torch.set_num_threads(tp.threads)
    dev = device_for(tp.device)
    deterministic_kernels(dev)
    folds = load_folds(params.folds.out)
    fold_list = list(iter_folds(folds, protocol))
    if not fold_list:
        raise ValueError(f"protocol {protocol!r} has no folds in {params.folds.out}")
    wa = window_arrays(load_windows(params.windows.out_dir))
    for modality in variants:
        for m in registry.variant(modality).modalities:
            if not wa.present[m.letter].any():
                raise ValueError(f"variant {registry.label(modality)} needs {m.label} data, "
                                 "but no window has it (sessions without that modality serve "
                                 f"{registry.BASE} only)")
    setups = {v: [prepare_fold(params, protocol, v, f, wa) for f in fold_list]
              for v in variants}
    widths = {g: len(setups[v][0].norm.features[g]) for v in variants
              for g in registry.variant(v).groups}
    columns = state_columns(variants, widths)
    settings = settings_of(tp)
    # every model twice: the paper's point model (MSE) and the Gaussian head (NLL), each
    # kind one stack; a seed starts both from the same GRU and mean head
    heads = (False, True) if gaussian else (False,)
    models = [(v, setup, seed, g) for g in heads for v in variants
              for setup in setups[v] for seed in tp.seed_list]
    trained: list[Trained] = []
    names = ' '.join(registry.label(v) for v in variants)
    for head in heads:
        if head and tp.gaussian_head == "frozen":  # the point models' heads, in their order
            point = list(zip(trained, [setup for _, setup, _, g in models if not g],
                             strict=True))
            with tqdm(total=len(point), desc=f"train {protocol} {names} (Gaussian, frozen)",
                      unit="model", disable=not progress) as bar:
                for t, setup in point:
                    trained += fit_frozen_heads([t.state_dict], [(setup.train, setup.val)],
                                                dev=dev)
                    bar.update(1)
            continue
        jobs = [Job(model_seed(seed, setup.fold), setup.train, setup.val,
                    regularization(tp, v, widths), columns[v])
                for v, setup, seed, g in models if g == head]
        desc = f"train {protocol} {names} ({'Gaussian, NLL' if head else 'MSE'})"
        with tqdm(desc=desc, unit="epoch", disable=not progress) as bar:  # total: on_epoch
            trained += train_stack(jobs, replace(settings, gaussian=head), dev,
                                   on_epoch=_epoch_counter(bar, len(jobs)), notify=bar.write)
    for v in variants:
        for g in heads:
            _remove_stale(params, protocol, method_of(v, g), {
                p for setup in setups[v] for seed in tp.seed_list
                for p in _outputs(params, protocol, method_of(v, g), setup.fold, seed)})
    specs = [finish_model(params, protocol, v, setup, seed, t, dev, g)
             for (v, setup, seed, g), t in tqdm(list(zip(models, trained, strict=True)),
                                                desc=f"train {protocol} predicting",
                                                unit="model", disable=not progress)]
    results = {(method_of(v, g), setup.fold, seed): {**spec.metrics, **spec.tags,
                                                     "predictions": spec.predictions}
               for (v, setup, seed, g), spec in zip(models, specs, strict=True)}
    for v in variants:
        journal = run_journal.Journal(tracking.identity(train_stage(protocol, v), params),
                                      [s for m, s in zip(models, specs, strict=True)
                                       if m[0] == v])
        run_journal.write_and_publish(
            journal, params.tracking.journal_dir,
            lambda runs, v=v: tqdm(runs, desc=f"train {protocol} {registry.label(v)} logging",
                                   unit="run", disable=not progress),
            gru_models.log_gru_model)
    for v in variants:
        kinds = {g: [i for i, m in enumerate(models) if m[0] == v and m[3] == g]
                 for g in heads}
        out = summary_path(tp, protocol, v)
        atomic_write_json(training_summary(protocol, v, tp, {
            g: ({(method_of(v, g), models[i][1].fold, models[i][2]):
                 results[(method_of(v, g), models[i][1].fold, models[i][2])] for i in rows},
                [trained[i].val_loss for i in rows]) for g, rows in kinds.items()}), out)
        curves = {g: {registry.label(v): [(trained[i].train_loss, trained[i].val_loss)
                                          for i in rows]} for g, rows in kinds.items()}
        plot_training_curves(f"{protocol} {registry.label(v)}: every model's training and "
                             "validation loss (bold: mean over the models still training)",
                             curves[False], out.with_suffix(".png"), gaussian=curves.get(True))
    return results


def summary_path(tp, protocol: str, variant: str) -> Path:
    """The training summary of one variant's stage (``reports/training/seen-RH.json``; the
    figure beside it, ``.png``)."""
    return Path(tp.report_dir) / f"{protocol}-{variant}.json"


def training_summary(protocol: str, variant: str, tp,
                     kinds: Mapping[bool, tuple[Mapping[tuple[str, int, int], dict],
                                                Sequence[Sequence[float]]]]) -> dict:
    """One variant's DVC metric (:func:`summary_path`): for the point model (top level)
    and the Gaussian head (``gaussian``; its loss is the NLL), the validation loss of the
    kept epochs (a fold's seed mean, then mean and std over folds, and the mean seed SD
    within a fold) and the epochs; and for each shorter patience, what it would have given
    (exactly: :func:`with_patience`, from every model's validation history): the share of
    model-epochs saved, the models whose kept epoch changes and the mean relative rise of
    their validation loss. ``kinds``: ``{gaussian: (results keyed (method, fold, seed),
    validation histories)}``. Validation windows only: what ``dvc exp show`` compares when
    a sweep chooses settings; the test metrics stay in the prediction files and the
    report."""
    out: dict = {
        "protocol": protocol, "variant": registry.label(variant), "regularization": {
            "weight_decay": tp.weight_decay, "dropout": tp.dropout,
            "input_dropout": dict(tp.input_dropout), "input_noise": dict(tp.input_noise)},
        **_selection_figures(*kinds[False], tp.patience)}
    if True in kinds:
        # a frozen head's history counts Adam steps of its fit, not epochs: no patience rule
        frozen = tp.gaussian_head == "frozen"
        out["gaussian"] = {"fit": tp.gaussian_head, **_selection_figures(
            *kinds[True], None if frozen else tp.patience)}
    return out


def _selection_figures(results: Mapping[tuple[str, int, int], dict],
                       histories: Sequence[Sequence[float]], patience: int | None) -> dict:
    folds = sorted({k for _, k, _ in results})
    per_fold = [[r["best_val_loss"] for (_, k, _), r in results.items() if k == fold]
                for fold in folds]
    means = [float(np.mean(x)) for x in per_fold]
    out: dict = {
        "best_val_loss_mean": float(np.mean(means)),
        "best_val_loss_std": float(np.std(means)),
        "best_val_loss_seed_sd": float(np.mean([np.std(x, ddof=1) if len(x) > 1 else 0.0
                                                for x in per_fold])),
        "best_epoch_min": min(r["best_epoch"] for r in results.values()),
        "best_epoch_max": max(r["best_epoch"] for r in results.values()),
        "stop_epoch_max": max(r["stop_epoch"] for r in results.values()),
        "models": len(results)}
    if patience is None:
        return out
    full = [with_patience(h, patience) for h in histories]
    epochs = sum(n for _, n in full)
    for p in range(1, patience):
        short = [with_patience(h, p) for h in histories]
        # relative rise over |loss|: an NLL may be negative
        out.setdefault("shorter_patience", {})[str(p)] = {
            "epochs_saved_share": 1 - sum(n for _, n in short) / epochs,
            "models_changed": sum(b > a for (a, _), (b, _) in zip(full, short, strict=True)),
            "val_loss_rise_mean": float(np.mean([(b - a) / abs(a) for (a, _), (b, _) in
                                                 zip(full, short, strict=True)]))}
    return out
