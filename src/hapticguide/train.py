"""The ``train`` stage: the residual GRU for one (protocol, modality), every fold inside.

Per fold: build inputs from the window shards, normalize with the fold's normalizer
(``data/norm``; R, P, H fitted on training sessions) and, for depth variants, a latent
normalizer fitted here on the training windows' latents (from the fold's own VAE); train on
the training sessions; after every epoch compute the loss on the fold's *validation*
sessions and keep the best epoch's weights (**our addition**: the paper trains a fixed 500
epochs and states no selection); predict the fold's test windows
(:func:`hapticguide.baselines.evaluation_windows`, shared with the baselines so every
method is scored on the same windows) and write them in physical units
(``data/predictions/<protocol>/<modality>/fold-<k>.parquet``).

Why the folds run inside one stage instead of one DVC stage per fold: importing torch and
mlflow and opening the tracking store costs about 5 s per process, more than one fold's
training on the default profile, so 44 per-fold stages would spend most of their time
starting up (``bench/results/train.json`` records the measured figures).

Checkpoints (``models/gru/<protocol>-<modality>/fold-<k>.pt``) hold the state dict, the
model config and both normalizers as plain types, so ``torch.load(weights_only=True)``
opens them and a checkpoint is usable on new data alone (:func:`load_checkpoint`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from hapticguide.baselines import evaluation_windows
from hapticguide.config import Params
from hapticguide.folds import iter_folds, load_folds
from hapticguide.geometry import compose
from hapticguide.metrics import summarize
from hapticguide.models.gru import ResidualGRU
from hapticguide.normalize import MinMaxNormalizer, norm_path
from hapticguide.predictions import Predictions, prediction_path, write_predictions
from hapticguide.windows import WindowArrays, load_windows, window_arrays

GROUPS = {"R": ("P",), "RH": ("P", "H"), "RD": ("P", "D"), "RHD": ("P", "H", "D")}
DISPLAY = {"R": "R", "RH": "R+H", "RD": "R+D", "RHD": "R+H+D"}


def device_for(choice: str) -> torch.device:
    if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()):
        return torch.device("cuda")
    return torch.device("cpu")


def latents_path(params: Params, protocol: str, fold: int) -> Path:
    return Path(params.vae.latents_dir) / protocol / f"fold-{fold}.parquet"


def window_latents(wa: WindowArrays, path: Path) -> np.ndarray:
    """``(n, steps, latent)`` latent means of each window tick; NaN where a tick has none."""
    table = pq.read_table(path, columns=["participant", "session", "t_ns", "z"])
    z = np.stack(table.column("z").to_numpy(zero_copy_only=False)).astype(np.float64)
    lat = pd.DataFrame({"participant": table.column("participant").to_numpy(zero_copy_only=False),
                        "session": table.column("session").to_numpy(zero_copy_only=False),
                        "t_ns": table.column("t_ns").to_numpy(), "row": np.arange(len(z))})
    n, steps = wa.t_ns.shape
    ticks = pd.DataFrame({"participant": np.repeat(wa.participant, steps),
                          "session": np.repeat(wa.session, steps),
                          "t_ns": wa.t_ns.reshape(-1)})
    rows = ticks.merge(lat, on=["participant", "session", "t_ns"], how="left")["row"]
    out = np.full((n * steps, z.shape[1]), np.nan)
    ok = rows.notna().to_numpy()
    out[ok] = z[rows[ok].astype(int).to_numpy()]
    return out.reshape(n, steps, z.shape[1])


@dataclass
class FoldData:
    """Normalized model inputs of one set of windows."""

    windows: WindowArrays
    robot: np.ndarray  # (n, steps, 5) normalized R for every tick (known robot data)
    state: np.ndarray  # (n, obs, k) normalized P ⊕ H ⊕ D on the observed ticks
    target: np.ndarray  # (n, pred, 3) normalized P on the predicted ticks


def usable(wa: WindowArrays, modality: str, latents: np.ndarray | None) -> np.ndarray:
    """Windows that have every modality the variant reads (on the observed ticks)."""
    ok = np.ones(len(wa), bool)
    if "H" in GROUPS[modality]:
        ok &= wa.has_haptic
    if "D" in GROUPS[modality]:
        ok &= np.isfinite(latents[:, : wa.obs_steps]).all(axis=(1, 2))
    return ok


def fold_inputs(wa: WindowArrays, modality: str, norm: MinMaxNormalizer,
                latents: np.ndarray | None) -> FoldData:
    """Normalized inputs and targets of windows ``wa`` (which must all be usable)."""
    obs = wa.obs_steps
    parts = {"P": wa.P, "H": wa.H, "D": latents}
    state = np.concatenate([norm.transform(parts[g][:, :obs], g) for g in GROUPS[modality]],
                           axis=-1)
    return FoldData(wa, norm.transform(wa.R, "R"), state, norm.transform(wa.P[:, obs:], "P"))


def _tensor(a: np.ndarray, dev: torch.device) -> torch.Tensor:
    return torch.as_tensor(a, dtype=torch.float32, device=dev)


def _loss(model: ResidualGRU, d: FoldData, idx: np.ndarray, dev: torch.device) -> torch.Tensor:
    """MSE of the predicted P (the paper's loss) on windows ``idx``."""
    pred = model(_tensor(d.robot[idx], dev), _tensor(d.state[idx], dev), d.target.shape[1])
    return torch.mean((pred[..., :3] - _tensor(d.target[idx], dev)) ** 2)


def evaluate_loss(model: ResidualGRU, d: FoldData, dev: torch.device, batch: int = 1024) -> float:
    model.eval()
    total = 0.0
    with torch.inference_mode():
        for i in range(0, len(d.target), batch):
            idx = np.arange(i, min(i + batch, len(d.target)))
            total += float(_loss(model, d, idx, dev)) * idx.size
    return total / max(len(d.target), 1)


def predict_world(model: ResidualGRU, d: FoldData, norm: MinMaxNormalizer,
                  dev: torch.device) -> np.ndarray:
    """World poses ``(n, pred, 3)`` of the person on the predicted ticks."""
    model.eval()
    with torch.inference_mode():
        out = model(_tensor(d.robot, dev), _tensor(d.state, dev), d.target.shape[1])
    rel = norm.inverse_transform(out[..., :3].double().cpu().numpy(), "P")
    return compose(d.windows.robot_window[:, d.windows.obs_steps:], rel)


def train_model(d_train: FoldData, d_val: FoldData, params: Params, seed: int,
                dev: torch.device, on_epoch=None) -> tuple[ResidualGRU, dict]:
    """Adam, gradient-norm clip, best validation epoch kept; deterministic for ``seed``."""
    tp = params.train
    torch.manual_seed(seed)
    model = ResidualGRU(d_train.robot.shape[-1], d_train.state.shape[-1], tp.hidden).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=tp.lr)
    rng = np.random.default_rng(seed)
    best = {"val_loss": float("inf"), "epoch": -1, "state": None}
    n = len(d_train.target)
    for epoch in range(tp.epochs):
        model.train()
        order = rng.permutation(n)
        total = 0.0
        for i in range(0, n, tp.batch_size):
            idx = order[i:i + tp.batch_size]
            opt.zero_grad()
            loss = _loss(model, d_train, idx, dev)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tp.grad_clip)
            opt.step()
            total += loss.item() * idx.size
        train_loss = total / n
        val_loss = evaluate_loss(model, d_val, dev)
        if on_epoch:
            on_epoch(epoch, train_loss, val_loss)
        if val_loss < best["val_loss"]:
            best = {"val_loss": val_loss, "epoch": epoch,
                    "state": {k: v.detach().clone() for k, v in model.state_dict().items()}}
    model.load_state_dict(best["state"])
    return model, {"best_epoch": best["epoch"], "best_val_loss": best["val_loss"]}


def checkpoint_path(params: Params, protocol: str, modality: str, fold: int) -> Path:
    return Path(params.train.models_dir) / f"{protocol}-{modality}" / f"fold-{fold}.pt"


def save_checkpoint(path: Path, model: ResidualGRU, config: dict, norm: MinMaxNormalizer,
                    info: dict) -> None:
    """Plain-typed dict (``weights_only=True`` loadable), written atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"state_dict": {k: v.cpu() for k, v in model.state_dict().items()},
                "config": config, "normalizer": norm.to_dict(), "info": info}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path | str) -> tuple[ResidualGRU, dict, MinMaxNormalizer]:
    """Model (eval mode), config and normalizer of a checkpoint, without unpickling code."""
    ckpt = torch.load(path, weights_only=True, map_location="cpu")
    cfg = ckpt["config"]
    model = ResidualGRU(cfg["n_robot"], cfg["n_state"], cfg["hidden"])
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), cfg, MinMaxNormalizer.from_dict(ckpt["normalizer"])


def _merge(a: dict, b: dict) -> dict:
    """One normalizer dict holding the groups of both (R, P, H and the latent D)."""
    return {**a, "groups": {**a["groups"], **b["groups"]}}


def fold_normalizer(params: Params, protocol: str, k: int, fold: dict, wa: WindowArrays,
                    latents: np.ndarray | None) -> MinMaxNormalizer:
    """The fold's R/P/H normalizer plus, for depth variants, D fitted on training latents."""
    norm = MinMaxNormalizer.load(norm_path(params.folds.norm_dir, protocol, k))
    if latents is None:
        return norm
    train = wa.in_sessions(fold["train"])
    lat = MinMaxNormalizer({"D": tuple(f"z{i}" for i in range(latents.shape[-1]))})
    lat.fit({"D": latents[train][:, : wa.obs_steps]}, sessions=fold["train"],
            protocol=protocol, fold=k)
    return MinMaxNormalizer.from_dict(_merge(norm.to_dict(), lat.to_dict()))


def train_fold(params: Params, protocol: str, modality: str, fold: dict, wa: WindowArrays,
               parent_id: str, stage: str) -> dict:
    """Train, select, predict and log one fold; returns its test metrics."""
    import mlflow

    from hapticguide import tracking

    k = int(fold["fold"])
    dev = device_for(params.train.device)
    latents = (window_latents(wa, latents_path(params, protocol, k))
               if "D" in GROUPS[modality] else None)
    norm = fold_normalizer(params, protocol, k, fold, wa, latents)
    ok = usable(wa, modality, latents)

    def subset(mask: np.ndarray) -> FoldData:
        return fold_inputs(wa.select(mask), modality, norm,
                           latents[mask] if latents is not None else None)

    test_mask = evaluation_windows(wa, fold)
    excluded = int((wa.in_sessions(fold["test"]) & ~test_mask).sum())
    if not ok[test_mask].all():
        raise ValueError(f"{protocol}-{k}: {int((~ok[test_mask]).sum())} evaluation windows "
                         f"lack a modality {DISPLAY[modality]} needs")
    d_train = subset(wa.in_sessions(fold["train"]) & ok)
    d_val = subset(wa.in_sessions(fold["val"]) & ok)
    d_test = subset(test_mask)
    if len(d_train.target) == 0 or len(d_val.target) == 0:
        raise ValueError(f"{protocol}-{k}: no training or validation windows with "
                         f"{DISPLAY[modality]}'s modalities")
    seed = params.train.seed * 1000 + k
    run_params = {**params.train.model_dump(exclude={"modalities"}), "protocol": protocol,
                  "modality": DISPLAY[modality], "fold": k, "train_windows": len(d_train.target),
                  "val_windows": len(d_val.target), "test_windows": len(d_test.target),
                  "test_windows_excluded": excluded,
                  "device": str(dev)}
    with tracking.fold_run(parent_id, "gru", protocol, DISPLAY[modality], k, stage, run_params):

        def log_epoch(epoch: int, train_loss: float, val_loss: float) -> None:
            mlflow.log_metrics({"train_loss": train_loss, "val_loss": val_loss}, step=epoch)

        model, info = train_model(d_train, d_val, params, seed, dev, log_epoch)
        obs = wa.obs_steps
        preds = Predictions(protocol, k, modality, d_test.windows.participant,
                            d_test.windows.session, d_test.windows.start_t_ns,
                            d_test.windows.t_ns[:, obs:], predict_world(model, d_test, norm, dev),
                            d_test.windows.human_world[:, obs:])
        write_predictions(preds, params.train.predictions_dir)
        metrics = summarize(preds.pred, preds.true)
        mlflow.log_metrics({f"test_{m}": v for m, v in metrics.items()})
        mlflow.log_metrics({"best_epoch": info["best_epoch"],
                            "best_val_loss": info["best_val_loss"]})
        config = {"modality": modality, "n_robot": d_train.robot.shape[-1],
                  "n_state": d_train.state.shape[-1], "hidden": params.train.hidden,
                  "obs_steps": obs, "pred_steps": wa.pred_steps, "tick_hz": params.ingest.tick_hz,
                  "groups": list(GROUPS[modality])}
        ckpt = checkpoint_path(params, protocol, modality, k)
        save_checkpoint(ckpt, model.cpu(), config, norm,
                        {**info, "protocol": protocol, "fold": k, "seed": seed})
        tracking.log_gru_model(model, config, ckpt)
    return {**metrics, **info}


def run_train_stage(params: Params, protocol: str, modality: str, progress: bool = True) -> dict:
    """Train every fold of ``protocol`` for variant ``modality``; returns per-fold metrics."""
    from hapticguide import tracking

    if modality not in params.train.modalities:
        raise ValueError(f"modality {modality!r} is not in train.modalities "
                         f"{params.train.modalities}")
    torch.set_num_threads(params.train.threads)
    torch.use_deterministic_algorithms(True)
    folds = load_folds(params.folds.out)
    fold_list = list(iter_folds(folds, protocol))
    if not fold_list:
        raise ValueError(f"protocol {protocol!r} has no folds in {params.folds.out}")
    wa = window_arrays(load_windows(params.windows.out_dir))
    for group, have, what in (("H", wa.has_haptic, "haptic"), ("D", wa.has_depth, "depth")):
        if group in GROUPS[modality] and not have.any():
            raise ValueError(f"variant {DISPLAY[modality]} needs {what} data, but no window "
                             "has it (sessions without that modality serve R only)")
    stage = f"train@{protocol}-{modality}"
    parent = tracking.parent_run("gru", protocol, DISPLAY[modality], stage)
    keep = {prediction_path(params.train.predictions_dir, protocol, modality, int(f["fold"]))
            for f in fold_list}
    for old in Path(params.train.predictions_dir, protocol, modality).glob("fold-*.parquet"):
        if old not in keep:
            old.unlink()
    results = {}
    for fold in tqdm(fold_list, desc=stage, unit="fold", disable=not progress):
        results[int(fold["fold"])] = train_fold(params, protocol, modality, fold, wa, parent,
                                                stage)
    tracking.update_parent(parent, folds=results)
    return results
