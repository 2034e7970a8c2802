"""A trained GRU as an MLflow model (a :data:`~hapticguide.pipeline.run_journal.ModelLogger`).

Its own module so that the stages logging no model (``ridge``, ``baselines``) do not import
the GRU, and rerun only when their own code changes.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import mlflow.pyfunc
import numpy as np
import torch
from mlflow.models import infer_signature

from hapticguide.models.gru import PackedGRU, load_gru
from hapticguide.pipeline import gru_pyfunc


def log_gru_model(checkpoint: Path | str) -> None:
    """Log a GRU checkpoint as the active run's MLflow model, which loads without pickle:
    :mod:`hapticguide.pipeline.gru_pyfunc` (its code) plus the checkpoint (artifact
    ``checkpoint``), with a signature; ``runs:/<run_id>/model`` is all
    :meth:`hapticguide.serving.predictor.Predictor.load` needs. Requirements are given so
    MLflow does not scan the environment."""
    model, config, _ = load_gru(checkpoint)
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
