"""The model's inputs: feature definitions and the one assembler of a variant's state.

Training (:mod:`hapticguide.pipeline.train`), the streaming predictor
(:mod:`hapticguide.serving.predictor`) and the export check
(:mod:`hapticguide.serving.export`) build the network's inputs here, so a model sees the
same numbers whichever way it is fed. Feature groups (paper Section III):

* R, the robot: wheel speeds ``v_l, v_r`` [m/s] and the pose change since the previous tick
  ``dx_R, dy_R`` [m], ``dth_R`` [rad] in the previous tick's robot frame;
* P, the person: ``x_HR, y_HR`` [m], ``th_HR`` [rad], the person's pose in the robot frame
  of the same tick;
* H, the haptic device: ``r_x, r_y`` [m] in the device frame;
* D, depth: the VAE latent mean of the tick's frame.

The modalities (H, D, and any other declared stream) and the variants made of them are
declared in :mod:`hapticguide.registry`: a variant reads R on every tick and its state
groups (:attr:`~hapticguide.registry.Variant.groups`: P first) on the observed ticks,
concatenated in that order.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hapticguide import registry
from hapticguide.geometry import relative_pose

R_FEATURES = ("v_l", "v_r", "dx_R", "dy_R", "dth_R")  # m/s, m/s, m, m, rad
P_FEATURES = ("x_HR", "y_HR", "th_HR")  # m, m, rad


def feature_groups() -> dict[str, tuple[str, ...]]:
    """The groups a normalizer fits on the window shards: R, P and each vector modality
    (a depth latent's group is fitted per fold, on the fold VAE's latents)."""
    return {registry.BASE: R_FEATURES, registry.PERSON: P_FEATURES,
            **{m.letter: m.features for m in registry.vector_modalities()}}


class Normalizer(Protocol):
    """What the assembler needs of a fitted normalizer (:mod:`hapticguide.data.normalize`)."""

    def transform(self, x: np.ndarray, group: str) -> np.ndarray: ...


@dataclass
class ModelData:
    """Normalized arrays of one model's windows, batch-major.

    ``robot (n, steps, 5)``: R on every tick (known robot data); ``state (n, obs, k)``: the
    variant's state groups on the observed ticks; ``target (n, pred, 3)``: P on the
    predicted ticks.
    """

    robot: np.ndarray  # (n, steps, n_robot)
    state: np.ndarray  # (n, obs, n_state)
    target: np.ndarray  # (n, pred, 3)

    def __len__(self) -> int:
        return len(self.target)


def robot_features(robot: np.ndarray, wheels: np.ndarray) -> np.ndarray:
    """R ``(n, 5)`` of ``n`` consecutive ticks: wheel speeds and the robot's pose change.

    ``robot``: world ``(n, 3)`` x, y, yaw; ``wheels``: ``(n, 2)`` v_l, v_r. The first tick
    has no predecessor, so its delta is NaN. This and :func:`person_features` are the one
    definition of the features, used by the windows stage and the streaming predictor.
    """
    delta = np.full((robot.shape[0], 3), np.nan)
    if robot.shape[0] > 1:
        delta[1:] = relative_pose(robot[:-1], robot[1:])
    return np.concatenate([wheels, delta], axis=1)


def person_features(robot: np.ndarray, human: np.ndarray) -> np.ndarray:
    """P ``(n, 3)``: the person's world pose ``human`` in the robot frame of the same tick."""
    return relative_pose(robot, human) if robot.shape[0] else np.zeros((0, 3))


def model_state(parts: Mapping[str, np.ndarray], groups: tuple[str, ...],
                norm: Normalizer) -> np.ndarray:
    """The network's state input: each group of ``groups`` normalized, concatenated on the
    last axis. ``parts``: group -> physical values on the observed ticks (``(..., obs, f)``)."""
    return np.concatenate([norm.transform(parts[g], g) for g in groups], axis=-1)
