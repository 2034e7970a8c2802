"""One (fold, seed) model of a variant: its seed, its checkpoint file and its predictions.

The conventions the ``train`` stage writes and the stages after it (adaptation, serving
benchmarks) read: model ``(seed, fold)`` is seeded with :func:`model_seed` and saved at
:func:`checkpoint_path`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.fold_inputs import FoldData
from hapticguide.data.normalize import MinMaxNormalizer
from hapticguide.geometry import compose, rotate_covariance
from hapticguide.models.gaussian_head import physical
from hapticguide.models.gru import ResidualGRU


def _tensor(a: np.ndarray, dev: torch.device) -> torch.Tensor:
    return torch.as_tensor(a, dtype=torch.float32, device=dev)


def _outputs(model: ResidualGRU, d: FoldData,
             dev: torch.device) -> tuple[np.ndarray, np.ndarray | None]:
    model.eval()
    with torch.inference_mode():
        out, spread = model.predict(_tensor(d.robot, dev), _tensor(d.state, dev),
                                    d.target.shape[1])
    return (out[..., :3].double().cpu().numpy(),
            None if spread is None else spread.double().cpu().numpy())


def predict_world(model: ResidualGRU, d: FoldData, norm: MinMaxNormalizer,
                  dev: torch.device) -> np.ndarray:
    """World poses ``(n, pred, 3)`` of the person on the predicted ticks."""
    out, _ = _outputs(model, d, dev)
    rel = norm.inverse_transform(out, registry.PERSON)
    return compose(d.windows.robot_window[:, d.windows.obs_steps:], rel)


def predict_gaussian(model: ResidualGRU, d: FoldData, norm: MinMaxNormalizer,
                     dev: torch.device) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Gaussian-head model's world poses ``(n, pred, 3)``, world position covariances
    ``(n, pred, 2, 2)`` (the head's robot-frame covariance turned by the robot's heading
    at each tick, as the mean is composed) and heading SDs ``(n, pred)``."""
    if not model.gaussian:
        raise ValueError("the model has no Gaussian head (trained with the MSE objective)")
    out, spread = _outputs(model, d, dev)
    robot = d.windows.robot_window[:, d.windows.obs_steps:]
    cov, yaw_sd = physical(spread, norm.scale(registry.PERSON))
    return (compose(robot, norm.inverse_transform(out, registry.PERSON)),
            rotate_covariance(cov, robot[..., 2]), yaw_sd)


def model_seed(seed: int, fold: int) -> int:
    """The torch/numpy seed of one (seed, fold) model."""
    return seed * 1000 + fold


def checkpoint_path(params: Params, protocol: str, modality: str, fold: int,
                    seed: int) -> Path:
    """``models/gru/<protocol>-<modality>/fold-<k>-seed-<s>.pt``."""
    return Path(params.train.models_dir) / f"{protocol}-{modality}" / \
        f"fold-{fold}-seed-{seed}.pt"
