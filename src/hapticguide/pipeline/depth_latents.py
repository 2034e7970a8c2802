"""Depth stages: one VAE per fold (``vae@<protocol>``) and its latents (``latents@<protocol>``).

Paper §III-B: the depth feature ``D = z`` is the latent of a VAE of the depth images; here
it is the 5-d latent *mean* of a VAE trained, per fold, on the depth frames of that fold's
**training** sessions only. The stages and their parameters are listed in the README
(Pipeline), the files they write in ``data/README.md``. This module reads the frames, logs
to MLflow and writes the files; the model is :mod:`hapticguide.models.vae` and its training
loop :func:`hapticguide.models.vae_training.fit_vae`.

``vae`` stage (:func:`run_vae_stage`, one process per protocol; the folds run inside it
because start-up dominates a fold's cost):

- frames: every non-null ``depth`` of the sessions in ``fold.train`` (read from
  ``windows.synced_dir``, the same synced sessions the windows stage cut);
- **our addition** (the paper trains a fixed 100 epochs): after every epoch the loss is
  computed on the frames of the fold's *validation* sessions (``fold.val``, never test)
  and the epoch with the lowest validation loss is the one saved. Should the validation
  sessions have no depth frame at all, the last epoch is kept and the run is tagged
  ``selection = last_epoch``;
- after selection, the model is evaluated once on the fold's *test* frames: ``test_loss``,
  ``test_recon_loss``, ``test_kl`` and ``test_rmse_mm`` (root mean squared error of the
  valid pixels, back in millimetres) are the held-out figures the parent run aggregates;
- everything is seeded (``vae.seed``: weights, shuffling, sampling) and run on
  ``vae.threads`` CPU threads, so a rerun (same torch build, machine and thread count)
  gives the same checkpoint and the same latents bit for bit. The VAE is small and trains
  on CPU (about 3 s an epoch for 3000 frames of 48x64 on two cores), which also keeps it
  off the GPU the GRU runs may hold.

Checkpoint ``<vae.models_dir>/<protocol>/fold-<fold>.pt`` (``torch.save`` of a plain dict,
loadable with ``torch.load(path, weights_only=True)``; see
:func:`hapticguide.models.vae.load_vae`)::

    {"format_version": 1, "state_dict": {...},
     "config": {"height": 48, "width": 64, "latent_dim": 5, "channels": [16, 32, 64],
                "max_depth_mm": 4500.0},            # DepthVAE.from_config(config)
     "epoch": 12,                                   # selected epoch, 1-based
     "val_loss": 31.7,                              # its validation loss (nan: no val frames)
     "selection": "val_loss",                       # or "last_epoch"
     "protocol": "seen", "fold": 0, "beta": 1.0, "seed": 1,
     "train_sessions": [...], "val_sessions": [...],
     "frames": {"train": 3110, "val": 580, "test": 920}}

MLflow (:mod:`hapticguide.pipeline.tracking`): one run per fold, kind ``vae``, modality ``D``,
stage ``vae@<protocol>``, nested under the ``vae-<protocol>-D`` parent: the ``vae`` params,
frame counts, per-epoch ``train_loss`` / ``val_loss`` / ``val_recon_loss`` / ``val_kl``
(step = epoch), ``selected_epoch`` / ``selected_val_loss``, the test metrics above, a PNG of
fixed validation frames against their reconstructions (``reconstructions.png``) and the
model (``model``: raw depth in mm ``(N, H, W)`` float32 -> latent mean ``(N, latent_dim)``,
with signature). The parent holds the fold mean/std of the test metrics.

``latents`` stage (:func:`run_latents_stage`): every depth frame of *all* the fold's
sessions (train, val and test: the latent is an input feature, and it comes from the fold's
own VAE, which never saw a test frame) is encoded to the latent mean and written to
``<vae.latents_dir>/<protocol>/fold-<fold>.parquet``
(:func:`hapticguide.data.schema.latents_schema`), one row per depth frame, sorted by
``(participant, session, t_ns)``::

    participant: string, session: string,
    t_ns: int64         (the tick, as in the synced session and the windows),
    depth_t_ns: int64   (stamp of the depth frame the tick uses),
    z: fixed_size_list<float32>[latent_dim]

Schema metadata: ``format_version``, ``protocol``, ``fold``, ``latent_dim``,
``max_depth_mm``, ``vae_checkpoint``, ``vae_epoch``. Ticks without a depth frame have no row.

Layout: one folder per protocol (``models/vae/seen/fold-0.pt``,
``data/latents/seen/fold-0.parquet``), so that the per-protocol DVC stages ``vae@<protocol>``
and ``latents@<protocol>`` own non-overlapping outputs (DVC refuses two stages writing the
same folder). Every file is written to a temporary
name and renamed; files of folds that no longer exist are removed by the stage functions.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.folds import PROTOCOLS, get_fold, iter_folds, load_folds
from hapticguide.data.schema import latents_schema
from hapticguide.io import atomic_path, latents_path, remove_stale
from hapticguide.models.checkpoints import save_checkpoint
from hapticguide.models.vae import (
    DEFAULT_CHANNELS,
    DepthVAE,
    LatentMeanEncoder,
    encode_frames,
    load_vae,
    scale_depth,
)
from hapticguide.models.vae_training import (
    INFERENCE_BATCH,
    DepthDataError,
    evaluate,
    fit_vae,
    torch_settings,
)

FORMAT_VERSION = 1
KIND, MODALITY = "vae", registry.DEPTH.letter
FIGURE_FRAMES = 6
PARENT_KEYS = ("loss", "recon_loss", "kl", "rmse_mm")  # aggregated as test_<key>_mean/std
_SYNCED_COLUMNS = ["t_ns", "depth_t_ns", "depth"]


# --------------------------------------------------------------------------------------
# frames
# --------------------------------------------------------------------------------------


def synced_index(synced_dir: Path | str) -> dict[str, Path]:
    """``{"participant/session": file}`` of the synced sessions (ids from file metadata)."""
    synced_dir = Path(synced_dir)
    if not synced_dir.is_dir():
        raise FileNotFoundError(f"synced sessions folder {synced_dir} does not exist "
                                "(run the sync stage first)")
    index: dict[str, Path] = {}
    for f in sorted(synced_dir.glob("*/*.parquet")):
        meta = pq.read_schema(f).metadata or {}
        p = meta.get(b"participant", f.parent.name.encode()).decode()
        s = meta.get(b"session", f.stem.encode()).decode()
        sid = f"{p}/{s}"
        if sid in index:
            raise ValueError(f"session id {sid} appears twice: {index[sid]} and {f}")
        index[sid] = f
    return index


def _keys_table(participant: list[str], session: list[str], t_ns: np.ndarray,
                depth_t_ns: np.ndarray) -> pa.Table:
    return pa.table({"participant": pa.array(participant, pa.string()),
                     "session": pa.array(session, pa.string()),
                     "t_ns": pa.array(t_ns, pa.int64()),
                     "depth_t_ns": pa.array(depth_t_ns, pa.int64())})


def load_frames(synced_dir: Path | str,
                sessions: Iterable[str]) -> tuple[np.ndarray, pa.Table]:
    """Depth frames of ``sessions`` (ids ``"participant/session"``) and their keys.

    Reads only the ``t_ns``, ``depth_t_ns`` and ``depth`` columns; ticks without a depth
    frame are skipped. Returns ``(frames, keys)``: ``frames`` uint16 mm ``(N, H, W)``
    (H, W from the files' ``depth_height`` / ``depth_width`` metadata, the same for every
    session), ``keys`` a table with ``participant``, ``session``, ``t_ns``, ``depth_t_ns``,
    rows in the order of ``frames``: sessions sorted by id, ticks by time.
    """
    wanted = sorted(set(sessions), key=lambda s: tuple(s.split("/", 1)))
    index = synced_index(synced_dir)
    missing = [s for s in wanted if s not in index]
    if missing:
        raise FileNotFoundError(f"sessions not found under {synced_dir}: {missing[:10]}"
                                f"{' ...' if len(missing) > 10 else ''} (folds and synced "
                                "sessions disagree: rerun the windows stage?)")
    shape: tuple[int, int] | None = None
    shape_of = ""
    chunks: list[np.ndarray] = []
    cols: dict[str, list] = {"participant": [], "session": [], "t_ns": [], "depth_t_ns": []}
    for sid in wanted:
        path = index[sid]
        table = pq.ParquetFile(path).read(columns=_SYNCED_COLUMNS)
        meta = table.schema.metadata or {}
        try:
            hw = (int(meta[b"depth_height"]), int(meta[b"depth_width"]))
        except KeyError:
            raise DepthDataError(f"{path}: no depth_height/depth_width in the schema "
                                 "metadata (not a synced session?)") from None
        if shape is None:
            shape, shape_of = hw, sid
        elif hw != shape:
            raise DepthDataError(f"depth frames of {sid} are {hw[0]}x{hw[1]} (height x "
                                 f"width) but those of {shape_of} are {shape[0]}x{shape[1]}")
        table = table.filter(pc.is_valid(table["depth"]))
        n = table.num_rows
        if n == 0:
            continue
        if table["depth_t_ns"].null_count:
            raise DepthDataError(f"{path}: ticks with a depth frame but a null depth_t_ns")
        depth = table["depth"].combine_chunks()
        if depth.type.list_size != hw[0] * hw[1]:
            raise DepthDataError(f"{path}: depth has {depth.type.list_size} pixels, metadata "
                                 f"says {hw[0]}x{hw[1]}")
        flat = pc.fill_null(depth.flatten(), 0).to_numpy(zero_copy_only=False)
        frames = flat.astype(np.uint16, copy=False).reshape(n, *hw)
        t_ns = table["t_ns"].to_numpy()
        order = np.argsort(t_ns, kind="stable")
        p, s = sid.split("/", 1)
        chunks.append(frames[order])
        cols["participant"] += [p] * n
        cols["session"] += [s] * n
        cols["t_ns"].append(t_ns[order])
        cols["depth_t_ns"].append(table["depth_t_ns"].to_numpy()[order])
    h, w = shape or (0, 0)
    frames = np.concatenate(chunks) if chunks else np.zeros((0, h, w), np.uint16)
    cat = (lambda a: np.concatenate(a) if a else np.zeros(0, np.int64))  # noqa: E731
    keys = _keys_table(cols["participant"], cols["session"], cat(cols["t_ns"]),
                       cat(cols["depth_t_ns"]))
    return frames, keys


# --------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------


def vae_path(models_dir: Path | str, protocol: str, fold: int) -> Path:
    """``<models_dir>/<protocol>/fold-<fold>.pt``."""
    return Path(models_dir) / protocol / f"fold-{fold}.pt"


# --------------------------------------------------------------------------------------
# MLflow extras
# --------------------------------------------------------------------------------------


def reconstruction_figure(model: DepthVAE, frames: np.ndarray, keys: pa.Table,
                          n: int = FIGURE_FRAMES):
    """Matplotlib figure: ``n`` evenly spaced frames (scaled input) over their reconstructions."""
    from matplotlib.figure import Figure  # no pyplot: no GUI backend involved

    idx = np.unique(np.linspace(0, len(frames) - 1, min(n, len(frames))).astype(int))
    x, mask = scale_depth(frames[idx], model.max_depth_mm)
    with torch.inference_mode():
        recon = model.eval()(x, sample=False).recon
    sid = pc.binary_join_element_wise(keys["participant"], keys["session"], "/").to_numpy(
        zero_copy_only=False)
    t_ns = keys["t_ns"].to_numpy()
    fig = Figure(figsize=(2.0 * len(idx), 2 * 2.0 * model.height / model.width + 0.9),
                 layout="constrained")
    axes = fig.subplots(2, len(idx), squeeze=False)
    for j, i in enumerate(idx):
        axes[0, j].imshow(x[j, 0].numpy(), cmap="gray", vmin=0, vmax=1)
        start = t_ns[sid == sid[i]].min()  # time since the session's first depth tick
        axes[0, j].set_title(f"{sid[i]}\nt = {(t_ns[i] - start) / 1e9:.2f} s", fontsize=7)
        shown = torch.where(mask[j, 0], recon[j, 0], torch.zeros(()))
        axes[1, j].imshow(shown.numpy(), cmap="gray", vmin=0, vmax=1)
        for ax in axes[:, j]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_ylabel("input")
    axes[1, 0].set_ylabel("reconstruction\n(valid pixels)")
    return fig


def _log_model(model: DepthVAE) -> str:
    """Log the latent-mean encoder (``LatentMeanEncoder``) to the active run; its model URI."""
    import mlflow
    import mlflow.pytorch
    from mlflow.models import infer_signature

    encoder = LatentMeanEncoder(copy.deepcopy(model)).eval()
    example = np.full((2, model.height, model.width), 1500.0, dtype=np.float32)
    with torch.inference_mode():
        out = encoder(torch.from_numpy(example)).numpy()
    # "pt2" (torch.export): a self-contained graph that loads without this package
    info = mlflow.pytorch.log_model(encoder, name="model", serialization_format="pt2",
                                    input_example=example,
                                    signature=infer_signature(example, out),
                                    pip_requirements=["torch"])
    return info.model_uri


# --------------------------------------------------------------------------------------
# the vae stage
# --------------------------------------------------------------------------------------


def train_vae_fold(params: Params, protocol: str, fold_id: int,
                   folds: Mapping[str, Any]) -> dict[str, Any]:
    """Train, select, save and log the VAE of one fold (see the module docstring).

    Raises :class:`DepthDataError` (run marked FAILED) when the fold's training sessions
    have no depth frame. Returns a summary: ``path``, ``epoch``, ``val_loss``, ``test``
    metrics, frame counts, ``run_id`` and ``seconds``.
    """
    from hapticguide.pipeline import tracking
    t0 = time.perf_counter()
    vp = params.vae
    fold = get_fold(folds, protocol, fold_id)
    name = f"{protocol}-{fold_id}"
    path = vae_path(vp.models_dir, protocol, fold_id)
    path.unlink(missing_ok=True)  # a failed rerun must not leave an outdated model behind
    stage = f"vae@{protocol}"
    ident = tracking.identity(stage, params)
    parent = tracking.parent_run(KIND, protocol, MODALITY, ident)
    run_params = {**vp.model_dump(exclude={"models_dir", "latents_dir"}),
                  "channels": list(DEFAULT_CHANNELS), "threads": params.vae.threads,
                  "synced_dir": params.windows.synced_dir}
    with torch_settings(params.vae.threads), tracking.fold_run(
            parent, KIND, protocol, MODALITY, fold_id, ident, run_params) as run:
        import mlflow

        synced = params.windows.synced_dir
        tracking.log_datasets(run.info.run_id, ident, [synced], fold)
        train_frames, _ = load_frames(synced, fold.train)
        if len(train_frames) == 0:
            raise DepthDataError(
                f"{name}: the fold's {len(fold.train)} training sessions have no depth "
                f"frame (under {synced}); the depth VAE cannot be trained. Record depth, or "
                f"leave the {MODALITY} variants out of train.modalities.")
        val_frames, val_keys = load_frames(synced, fold.val)
        test_frames, _ = load_frames(synced, fold.test)
        counts = {"train": len(train_frames), "val": len(val_frames), "test": len(test_frames)}
        h, w = train_frames.shape[1:]
        mlflow.log_params({"frames_train": counts["train"], "frames_val": counts["val"],
                           "frames_test": counts["test"], "input_shape": f"1x{h}x{w}"})

        def log_epoch(epoch: int, metrics: dict[str, float]) -> None:
            mlflow.log_metrics(metrics, step=epoch)

        fit = fit_vae(train_frames, val_frames, epochs=vp.epochs, batch_size=vp.batch_size,
                      lr=vp.lr, beta=vp.beta, latent_dim=vp.latent_dim,
                      max_depth_mm=vp.max_depth_mm, seed=vp.seed, on_epoch=log_epoch)
        model = fit.model
        ckpt = {"format_version": FORMAT_VERSION, "state_dict": model.state_dict(),
                "config": model.config(), "epoch": fit.epoch, "val_loss": fit.val_loss,
                "selection": fit.selection, "protocol": protocol, "fold": int(fold_id),
                "beta": float(vp.beta), "seed": int(vp.seed),
                "train_sessions": sorted(fold.train), "val_sessions": sorted(fold.val),
                "frames": counts}
        test = evaluate(model, test_frames, vp.beta)
        final = {"selected_epoch": float(fit.epoch), **{f"test_{k}": v for k, v in
                                                         test.items() if math.isfinite(v)}}
        if math.isfinite(fit.val_loss):
            final["selected_val_loss"] = fit.val_loss
        mlflow.log_metrics(final)
        mlflow.set_tag("selection", fit.selection)
        fig_frames, fig_keys = ((val_frames, val_keys) if len(val_frames) else
                                load_frames(synced, fold.train))
        mlflow.log_figure(reconstruction_figure(model, fig_frames, fig_keys),
                          "reconstructions.png")
        model_uri = _log_model(model)
        save_checkpoint(ckpt, path)  # last: a run that fails on the way leaves no model file
        run_id = run.info.run_id
    tracking.update_parent(parent, [f"test_{k}" for k in PARENT_KEYS])
    return {"protocol": protocol, "fold": int(fold_id), "path": str(path),
            "epoch": fit.epoch, "val_loss": fit.val_loss, "selection": fit.selection,
            "test": test, "frames": counts, "run_id": run_id, "model_uri": model_uri,
            "seconds": time.perf_counter() - t0}


def _protocols(protocol: str | None) -> tuple[str, ...]:
    if protocol is None:
        return PROTOCOLS
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; have {list(PROTOCOLS)}")
    return (protocol,)


def _remove_stale(out_dir: Path, protocols: tuple[str, ...], keep: set[Path],
                  suffix: str) -> list[str]:
    """Delete fold files (and temporaries) of ``protocols`` not in ``keep``; the folders stay."""
    removed = []
    for p in protocols:
        folder = out_dir / p
        folder.mkdir(parents=True, exist_ok=True)  # a DVC output even with no fold
        removed += remove_stale(folder, [f"fold-*{suffix}", f"fold-*{suffix}.tmp"], keep)
    return sorted(str(f) for f in removed)


def run_vae_stage(params: Params, protocol: str | None = None, *,
                  progress: bool = True) -> dict[str, Any]:
    """Train the VAE of every fold of ``protocol`` (both protocols when None).

    Folds come from ``folds.out``. Model files of folds that no longer exist are removed.
    Returns ``{"folds": [train_vae_fold summaries], "removed": [paths]}``.
    """
    from tqdm import tqdm

    from hapticguide.pipeline import tracking
    tracking.setup()  # an unreachable store fails now, not after the training
    protocols = _protocols(protocol)
    folds = load_folds(params.folds.out)
    jobs = [(p, f.fold) for p in protocols for f in iter_folds(folds, p)]
    results = []
    with tqdm(jobs, desc="vae", unit="fold", disable=not progress) as bar:
        for p, k in bar:
            bar.set_postfix_str(f"{p}-{k}")
            results.append(train_vae_fold(params, p, k, folds))
    keep = {Path(r["path"]) for r in results}
    removed = _remove_stale(Path(params.vae.models_dir), protocols, keep, ".pt")
    return {"folds": results, "removed": removed}


# --------------------------------------------------------------------------------------
# the latents stage
# --------------------------------------------------------------------------------------


def write_latents_fold(params: Params, protocol: str, fold: int,
                       folds: Mapping[str, Any] | None = None, *,
                       frames: tuple[np.ndarray, pa.Table] | None = None) -> Path:
    """Encode every depth frame of the fold's sessions with its VAE; write the latents file.

    ``folds`` defaults to ``folds.out``; ``frames`` (``load_frames`` of all the fold's
    sessions) lets :func:`run_latents_stage` read the synced sessions once for all folds.
    Raises when the checkpoint was trained on other training sessions than the fold's
    (folds changed since the vae stage ran).
    """
    vp = params.vae
    folds = folds if folds is not None else load_folds(params.folds.out)
    entry = get_fold(folds, protocol, fold)
    ckpt_path = vae_path(vp.models_dir, protocol, fold)
    with torch_settings(params.vae.threads):
        model, ckpt = load_vae(ckpt_path)
        if sorted(ckpt.get("train_sessions", [])) != sorted(entry.train):
            raise ValueError(f"{ckpt_path} was trained on other sessions than the training "
                             f"sessions of {protocol}-{fold} in the folds: rerun the vae stage")
        sessions = sorted({*entry.train, *entry.val, *entry.test})
        if frames is None:
            frames = load_frames(params.windows.synced_dir, sessions)
        arr, keys = frames
        ids = set(pc.binary_join_element_wise(keys["participant"], keys["session"], "/")
                  .to_pylist()) if keys.num_rows else set()
        if not ids <= set(sessions):
            raise ValueError(f"frames of sessions outside {protocol}-{fold}: "
                             f"{sorted(ids - set(sessions))[:5]}")
        if arr.shape[1:] != (model.height, model.width) and len(arr):
            raise DepthDataError(f"depth frames are {arr.shape[1]}x{arr.shape[2]}, the VAE "
                                 f"{ckpt_path} expects {model.height}x{model.width}")
        z = encode_frames(model, arr, INFERENCE_BATCH)
    meta = {"format_version": FORMAT_VERSION, "protocol": protocol, "fold": fold,
            "latent_dim": model.latent_dim, "max_depth_mm": model.max_depth_mm,
            "vae_checkpoint": str(ckpt_path), "vae_epoch": ckpt["epoch"]}
    schema = latents_schema(model.latent_dim, meta)
    zcol = pa.FixedSizeListArray.from_arrays(pa.array(z.reshape(-1), pa.float32()),
                                             model.latent_dim)
    table = pa.Table.from_arrays([*keys.columns, zcol], schema=schema)
    table = table.sort_by([("participant", "ascending"), ("session", "ascending"),
                           ("t_ns", "ascending")])
    out = latents_path(vp.latents_dir, protocol, fold)
    with atomic_path(out) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return out


def run_latents_stage(params: Params, protocol: str | None = None, *,
                      progress: bool = True) -> dict[str, Any]:
    """Latents of every fold of ``protocol`` (both when None); frames are read once.

    Latents files of folds that no longer exist are removed. Returns
    ``{"files": {"<protocol>-<fold>": path}, "frames": N, "removed": [paths]}``.
    """
    from tqdm import tqdm

    protocols = _protocols(protocol)
    folds = load_folds(params.folds.out)
    frames = load_frames(params.windows.synced_dir, folds["sessions"])
    jobs = [(p, f.fold) for p in protocols for f in iter_folds(folds, p)]
    files: dict[str, str] = {}
    with tqdm(jobs, desc="latents", unit="fold", disable=not progress) as bar:
        for p, k in bar:
            files[f"{p}-{k}"] = str(write_latents_fold(params, p, k, folds, frames=frames))
    keep = {Path(f) for f in files.values()}
    removed = _remove_stale(Path(params.vae.latents_dir), protocols, keep, ".parquet")
    return {"files": files, "frames": len(frames[0]), "removed": removed}
