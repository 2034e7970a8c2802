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

import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.fold_inputs import FoldSetup, data_inputs, prepare_fold
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.data.predictions import prediction_path, predictions_of, write_predictions
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.evaluation.training_curves import plot_training_curves
from hapticguide.io import atomic_write_json, remove_stale
from hapticguide.models.fold_model import checkpoint_path, model_seed, predict_world
from hapticguide.models.gru import GRUConfig, PackedGRU, ResidualGRU, save_gru
from hapticguide.models.regularization import Regularization
from hapticguide.models.stacked_training import (
    Job,
    Trained,
    deterministic_kernels,
    settings_of,
    train_stack,
    with_patience,
)
from hapticguide.pipeline.stage_identity import StageIdentity, train_stage


def device_for(choice: str) -> torch.device:
    if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()):
        return torch.device("cuda")
    return torch.device("cpu")


def _log_history(run_id: str, trained: Trained) -> None:
    """Per-epoch train/val loss of one model (step = epoch)."""
    from hapticguide.pipeline import tracking

    tracking.log_curves(run_id, {"train_loss": dict(enumerate(trained.train_loss)),
                                 "val_loss": dict(enumerate(trained.val_loss))})


def log_gru_model(model, config: GRUConfig, checkpoint: Path) -> None:
    """Log a trained GRU as an MLflow model that loads without pickle.

    The model is :mod:`hapticguide.pipeline.gru_pyfunc` (its code) plus the checkpoint (artifact
    ``checkpoint``), with a signature; ``runs:/<run_id>/model`` is all
    :meth:`hapticguide.serving.predictor.Predictor.load` needs. Requirements are given explicitly so
    MLflow does not scan the environment.
    """
    import mlflow.pyfunc
    from mlflow.models import infer_signature

    from hapticguide.pipeline import gru_pyfunc
    obs, pred = config.obs_steps, config.pred_steps
    packed = PackedGRU(model.cpu().eval(), obs, pred)
    example = np.zeros((1, obs + pred, config.n_robot + config.n_state), np.float32)
    with torch.inference_mode():
        out = packed(torch.from_numpy(example)).numpy()
    # the signature is given, so MLflow's advice to add an input example (which costs a
    # model load per fold) does not apply
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*input example was not provided")
        mlflow.pyfunc.log_model(
            name="model", python_model=gru_pyfunc.__file__,
            artifacts={gru_pyfunc.ARTIFACT: str(checkpoint)},
            signature=infer_signature(example, out),
            pip_requirements=[f"torch=={torch.__version__.split('+')[0]}", "hapticguide"])


def finish_model(params: Params, protocol: str, modality: str, setup: FoldSetup, seed: int,
                 trained: Trained, parent_id: str, ident: StageIdentity,
                 dev: torch.device) -> dict:
    """Log, predict and save one trained (fold, seed) model; returns its training figures
    and prediction file. Its test metrics are the ``evaluate`` stage's (from that file)."""
    import mlflow

    from hapticguide.pipeline import tracking
    k, tp = setup.fold, params.train
    d_train, d_test = setup.train, setup.test
    run_params = {**tp.model_dump(exclude={"modalities", "seeds"}), "seed": seed,
                  "model_seed": model_seed(seed, k), "protocol": protocol,
                  "modality": registry.label(modality), "fold": k,
                  "train_windows": len(d_train.target), "val_windows": len(setup.val.target),
                  "test_windows": len(d_test.target), "test_windows_excluded": setup.excluded,
                  "device": str(dev)}
    path = prediction_path(tp.predictions_dir, protocol, modality, k, seed)
    with tracking.fold_run(parent_id, "gru", protocol, registry.label(modality), k, ident,
                           run_params, seed=seed, predictions=path) as run:
        _log_history(run.info.run_id, trained)
        tracking.log_datasets(run.info.run_id, ident, data_inputs(params, protocol, modality),
                              setup.entry)
        model = ResidualGRU(d_train.robot.shape[-1], d_train.state.shape[-1], tp.hidden)
        model.load_state_dict(trained.state_dict)
        obs = d_test.windows.obs_steps
        write_predictions(predictions_of(
            d_test.windows, predict_world(model, d_test, setup.norm, torch.device("cpu")),
            protocol, k, modality, seed), tp.predictions_dir)
        info = {"best_epoch": trained.best_epoch, "stop_epoch": trained.stop_epoch,
                "best_val_loss": trained.best_val_loss}
        mlflow.log_metrics(info)
        mlflow.set_tag("stopped_by", trained.stopped_by)
        config = GRUConfig(modality=modality, n_robot=d_train.robot.shape[-1],
                           n_state=d_train.state.shape[-1], hidden=tp.hidden, obs_steps=obs,
                           pred_steps=d_test.windows.pred_steps, tick_hz=params.ingest.tick_hz,
                           groups=registry.variant(modality).groups)
        ckpt = checkpoint_path(params, protocol, modality, k, seed)
        save_gru(ckpt, model, config, setup.norm,
                 {**info, "stopped_by": trained.stopped_by, "protocol": protocol,
                  "fold": k, "seed": seed, "model_seed": model_seed(seed, k)})
        log_gru_model(model, config, ckpt)
    return {**info, "stopped_by": trained.stopped_by, "predictions": str(path)}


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


def run_train_stage(params: Params, protocol: str, modalities: Sequence[str] | None = None,
                    progress: bool = True) -> dict[tuple[str, int, int], dict]:
    """Train every (variant, fold, seed) of ``protocol`` as one stack.

    ``modalities``: the variants to train (default: all of ``train.modalities``). Returns
    each model's best and stop epoch, best validation loss and prediction file, keyed
    ``(modality, fold, seed)``.
    """
    from hapticguide.pipeline import tracking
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
    models = [(v, setup, seed) for v in variants for setup in setups[v]
              for seed in tp.seed_list]
    jobs = [Job(model_seed(seed, setup.fold), setup.train, setup.val,
                regularization(tp, v, widths), columns[v]) for v, setup, seed in models]
    desc = f"train {protocol} {' '.join(registry.label(v) for v in variants)}"
    bar = tqdm(total=tp.max_epochs, desc=desc, unit="epoch", disable=not progress)

    def on_epoch(epoch: int, live: int) -> None:
        bar.update(1)
        bar.set_postfix_str(f"{live}/{len(jobs)} models training")

    trained = train_stack(jobs, settings_of(tp), dev, on_epoch=on_epoch,
                          notify=bar.write)
    bar.close()
    idents = {v: tracking.identity(train_stage(protocol, v), params) for v in variants}
    parents = {v: tracking.parent_run("gru", protocol, registry.label(v), idents[v])
               for v in variants}
    for v in variants:
        _remove_stale(params, protocol, v, {p for setup in setups[v] for seed in tp.seed_list
                                            for p in _outputs(params, protocol, v, setup.fold,
                                                              seed)})
    results = {}
    for (v, setup, seed), t in tqdm(list(zip(models, trained, strict=True)),
                                    desc=f"{desc} logging", unit="model",
                                    disable=not progress):
        results[(v, setup.fold, seed)] = finish_model(params, protocol, v, setup, seed, t,
                                                      parents[v], idents[v], dev)
    for v in variants:
        tracking.update_parent(parents[v], ["best_val_loss"], folds=[s.fold for s in setups[v]])
        mine = [i for i, (m, _, _) in enumerate(models) if m == v]
        keys = [(v, models[i][1].fold, models[i][2]) for i in mine]
        out = summary_path(tp, protocol, v)
        atomic_write_json(training_summary(protocol, v, tp, {k: results[k] for k in keys},
                                           [trained[i].val_loss for i in mine]), out)
        plot_training_curves(f"{protocol} {registry.label(v)}: every model's training and "
                             "validation loss (bold: mean over the models still training)",
                             {registry.label(v): [(trained[i].train_loss, trained[i].val_loss)
                                                  for i in mine]}, out.with_suffix(".png"))
    return results


def summary_path(tp, protocol: str, variant: str) -> Path:
    """The training summary of one variant's stage (``reports/training/seen-RH.json``; the
    figure beside it, ``.png``)."""
    return Path(tp.report_dir) / f"{protocol}-{variant}.json"


def training_summary(protocol: str, variant: str, tp,
                     results: Mapping[tuple[str, int, int], dict],
                     histories: Sequence[Sequence[float]]) -> dict:
    """One variant's DVC metric (:func:`summary_path`): the validation loss of the kept
    epochs (a fold's seed mean, then mean and std over folds, and the mean seed SD within
    a fold) and the epochs; and for each shorter patience, what it would have given
    (exactly: :func:`with_patience`, from every model's validation ``histories``): the
    share of model-epochs saved, the models whose kept epoch changes and the mean relative
    rise of their validation loss. Validation windows only: what ``dvc exp show`` compares
    when a sweep chooses settings; the test metrics stay in the prediction files and the
    report."""
    folds = sorted({k for _, k, _ in results})
    per_fold = [[r["best_val_loss"] for (_, k, _), r in results.items() if k == fold]
                for fold in folds]
    means = [float(np.mean(x)) for x in per_fold]
    out: dict = {
        "protocol": protocol, "variant": registry.label(variant), "regularization": {
            "weight_decay": tp.weight_decay, "dropout": tp.dropout,
            "input_dropout": dict(tp.input_dropout), "input_noise": dict(tp.input_noise)},
        "best_val_loss_mean": float(np.mean(means)),
        "best_val_loss_std": float(np.std(means)),
        "best_val_loss_seed_sd": float(np.mean([np.std(x, ddof=1) if len(x) > 1 else 0.0
                                                for x in per_fold])),
        "best_epoch_min": min(r["best_epoch"] for r in results.values()),
        "best_epoch_max": max(r["best_epoch"] for r in results.values()),
        "stop_epoch_max": max(r["stop_epoch"] for r in results.values()),
        "models": len(results)}
    full = [with_patience(h, tp.patience) for h in histories]
    epochs = sum(n for _, n in full)
    for p in range(1, tp.patience):
        short = [with_patience(h, p) for h in histories]
        out.setdefault("shorter_patience", {})[str(p)] = {
            "epochs_saved_share": 1 - sum(n for _, n in short) / epochs,
            "models_changed": sum(b > a for (a, _), (b, _) in zip(full, short, strict=True)),
            "val_loss_rise_mean": float(np.mean([b / a - 1 for (a, _), (b, _) in
                                                 zip(full, short, strict=True)]))}
    return out
