"""Inputs the benchmarks build for themselves in a scratch folder.

Why: a benchmark that reads what ``dvc repro`` left behind (checkpoints, window shards,
synced sessions) silently measures nothing once that layout changes or in a fresh clone.
Its ``--smoke`` run (``bench/results_file.py``) builds instead, in well under a second:

* :func:`tiny_workspace`: synced sessions, window shards, folds and normalizers of
  ``tests/synthetic_sessions.py`` (2 participants x 3 sessions, the pipeline's own writers),
  and the parameters pointing at them;
* :func:`random_gru` / :func:`random_vae`: randomly initialised checkpoints written with the
  project's own writers where the ``train`` and ``vae`` stages put theirs, so a benchmark
  finds them exactly as it finds trained ones (timing does not depend on the weights);
* :func:`sim_profile`: the simulator's parameters with a shorter, smaller profile and its
  outputs in the scratch folder.

The pipeline stages are imported where they are used: they pull in MLflow, a second of
start-up the simulator benchmarks, which need only :func:`sim_profile`, do not pay.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.fold_inputs import fold_normalizer
from hapticguide.data.folds import get_fold, load_folds
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.models.checkpoints import save_checkpoint
from hapticguide.models.fold_model import checkpoint_path, model_seed
from hapticguide.models.gru import GRUConfig, ResidualGRU, save_gru
from hapticguide.models.vae import DepthVAE

TESTS_DIR = Path(__file__).resolve().parents[1] / "tests"
#: one convolution: the synthetic sessions' depth frames are 4x3 pixels
TINY_VAE_CHANNELS = (8,)


def _synthetic_sessions() -> Any:
    """The test suite's factory of synced sessions (``tests/synthetic_sessions.py``)."""
    if str(TESTS_DIR) not in sys.path:
        sys.path.insert(0, str(TESTS_DIR))
    import synthetic_sessions

    return synthetic_sessions


def tiny_workspace(params: Params, root: Path, ticks: int = 40) -> Params:
    """``params`` pointing at a tiny synced data set, its windows, folds and normalizers,
    all under ``root`` (sessions of ``ticks`` 4 Hz ticks; ``train`` shrunk to hidden 8,
    2 epochs, 1 seed, 1 thread; models and predictions under ``root`` too)."""
    return _synthetic_sessions().build_dataset(params, root, ticks)


def random_gru(params: Params, protocol: str, modality: str, fold: int, seed: int) -> Path:
    """An untrained GRU of ``modality`` at the fold's checkpoint path, with the fold's
    normalizer (depth variants: a D range fitted on random latents)."""
    wa = window_arrays(load_windows(params.windows.out_dir))
    latents = None
    if registry.variant(modality).frames:
        rng = np.random.default_rng(fold)
        latents = rng.normal(size=(len(wa), wa.obs_steps, params.vae.latent_dim))
    entry = get_fold(load_folds(params.folds.out), protocol, fold)
    norm = fold_normalizer(params, protocol, fold, entry, wa, latents)
    n_robot, n_state = len(norm.features["R"]), sum(len(norm.features[g])
                                                   for g in registry.variant(modality).groups)
    torch.manual_seed(model_seed(seed, fold))
    model = ResidualGRU(n_robot, n_state, params.train.hidden)
    config = GRUConfig(modality=modality, n_robot=n_robot, n_state=n_state,
                       hidden=params.train.hidden, obs_steps=wa.obs_steps,
                       pred_steps=wa.pred_steps, tick_hz=params.ingest.tick_hz,
                       groups=registry.variant(modality).groups)
    return save_gru(checkpoint_path(params, protocol, modality, fold, seed), model, config,
                    norm, {"protocol": protocol, "fold": fold, "seed": seed, "untrained": True})


def random_vae(params: Params, protocol: str, fold: int, *, full_size: bool = False) -> Path:
    """An untrained VAE at the ``vae`` stage's path: for the tiny workspace's frames, or
    (``full_size``) the stage's own network at ``ingest.depth_size``, the frames a recorded
    session's depth images are downsampled to."""
    from hapticguide.pipeline.depth_latents import vae_path

    ss = _synthetic_sessions()
    torch.manual_seed(fold)
    if full_size:
        width, height = params.ingest.depth_size
        model = DepthVAE(height, width, params.vae.latent_dim,
                         max_depth_mm=params.vae.max_depth_mm)
    else:
        model = DepthVAE(ss.DH, ss.DW, params.vae.latent_dim, TINY_VAE_CHANNELS,
                         params.vae.max_depth_mm)
    return save_checkpoint({"state_dict": model.state_dict(), "config": model.config()},
                           vae_path(params.vae.models_dir, protocol, fold))


def sim_profile(params: Params, root: Path, **sim: Any) -> Params:
    """``params`` with ``sim`` fields replaced (e.g. ``duration_s``, ``participants``) and
    the simulator's outputs (sessions, truth, calibration report) under ``root``."""
    s = params.sim.model_copy(update={"out_dir": str(root / "raw"), **sim})
    cal = params.calibration.model_copy(update={"report_json": str(root / "calibration.json"),
                                                "truth_file": str(root / "truth.parquet")})
    return params.model_copy(update={"sim": s, "calibration": cal})


#: the simulated sessions of a smoke run: long enough for the sync stage's 20 ticks
SMOKE_SESSION_S = (6.0, 6.0)
