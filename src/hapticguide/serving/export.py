"""Export a trained GRU checkpoint as one self-contained ``torch.export`` program (``.pt2``).

A robot stack loads it with ``torch.export.load(path).module()`` (Python, without this
package) or compiles it ahead of time for C++ with AOTInductor, and needs nothing else: the
fold's min/max normalizer is folded into the module as buffers, so it takes and returns
physical units. ``torch.export`` rather than TorchScript (deprecated in torch 2.13) or ONNX
(a further dependency); the batch size is dynamic, the 8 + 12 ticks are fixed.

Interface of the exported module (``forward(robot, state)``):

* ``robot``: float32 ``(B, obs + pred, 5)``, R per tick (v_l, v_r [m/s], dx_R, dy_R [m],
  dth_R [rad]; :func:`hapticguide.data.features.robot_features`), the last tick unused;
* ``state``: float32 ``(B, obs, k)``, the observed P (x, y, yaw of the person in the robot
  frame [m, rad]) followed by each modality's group the variant reads (H: r_x, r_y [m];
  D: the depth latent), in the order of ``groups`` in the embedded JSON;
* returns float32 ``(B, pred, 3)``: the person's pose in the robot frame of each future tick
  (compose with the robot's planned world pose to get world coordinates);
* a Gaussian-head checkpoint returns ``(pose, cov, yaw_sd)``: that pose, the position
  covariance ``(B, pred, 2, 2)`` [m²] in the same robot frame (rotate it with the planned
  heading for the world: ``R cov Rᵀ``) and the heading SD ``(B, pred)`` [rad], as the model
  predicts them (:func:`hapticguide.models.gaussian_head.physical`; the fold's conformal
  factor is not applied).

The file embeds ``hapticguide.json`` (``extra_files``): the checkpoint's model config and
normalizer, for provenance. :func:`check_export` is the test that the export reproduces the
eager model.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hapticguide import registry
from hapticguide.data.features import model_state
from hapticguide.data.normalize import MinMaxNormalizer
from hapticguide.io import atomic_path
from hapticguide.models.gaussian_head import RHO_MAX, physical
from hapticguide.models.gru import ResidualGRU, load_gru
from hapticguide.serving.predictor import local_checkpoint

EXTRA_FILE = "hapticguide.json"


def _affine(norm: MinMaxNormalizer, groups: tuple[str, ...],
            inverse: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """``scale, shift`` with ``f(x) == x * scale + shift`` for the groups concatenated.

    ``f`` is the normalizer's transform (or inverse transform), which is affine per feature.
    """
    scale, shift = [], []
    for g in groups:
        f = norm.inverse_transform if inverse else norm.transform
        zero = f(np.zeros(len(norm.features[g])), g)
        scale.append(f(np.ones(len(norm.features[g])), g) - zero)
        shift.append(zero)
    return (torch.tensor(np.concatenate(scale), dtype=torch.float32),
            torch.tensor(np.concatenate(shift), dtype=torch.float32))


class DeployedGRU(nn.Module):
    """:class:`ResidualGRU` with normalization and the inverse of P built in."""

    def __init__(self, model: ResidualGRU, norm: MinMaxNormalizer, groups: tuple[str, ...],
                 pred: int):
        super().__init__()
        self.model, self.pred = model, pred
        r_scale, r_shift = _affine(norm, (registry.BASE,))
        s_scale, s_shift = _affine(norm, groups)
        p_scale, p_shift = _affine(norm, (registry.PERSON,), inverse=True)
        for name, t in (("r_scale", r_scale), ("r_shift", r_shift), ("s_scale", s_scale),
                        ("s_shift", s_shift), ("p_scale", p_scale), ("p_shift", p_shift)):
            self.register_buffer(name, t)

    def forward(self, robot: torch.Tensor, state: torch.Tensor
                ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out, spread = self.model.predict(robot * self.r_scale + self.r_shift,
                                         state * self.s_scale + self.s_shift, self.pred)
        pose = out[..., :3] * self.p_scale + self.p_shift
        if spread is None:
            return pose
        # gaussian_head.physical in torch (check_export holds the two equal)
        sx = torch.exp(spread[..., 0]) * self.p_scale[0]
        sy = torch.exp(spread[..., 1]) * self.p_scale[1]
        sxy = RHO_MAX * torch.tanh(spread[..., 2]) * sx * sy
        cov = torch.stack([torch.stack([sx * sx, sxy], -1), torch.stack([sxy, sy * sy], -1)], -2)
        return pose, cov, torch.exp(spread[..., 3]) * self.p_scale[2]


def export_checkpoint(checkpoint: Path | str, out: Path | str) -> Path:
    """Write the ``torch.export`` program of ``checkpoint`` to ``out`` (atomically).

    ``checkpoint``: a file or an MLflow model URI (``models:/<name>@champion``), as
    :meth:`~hapticguide.serving.predictor.Predictor.load` takes.
    """
    model, config, norm = load_gru(local_checkpoint(checkpoint))
    obs, pred = config.obs_steps, config.pred_steps
    deployed = DeployedGRU(model, norm, config.groups, pred).eval()
    batch = torch.export.Dim("batch")
    example = (torch.zeros(2, obs + pred, config.n_robot), torch.zeros(2, obs, config.n_state))
    program = torch.export.export(deployed, example,
                                  dynamic_shapes=({0: batch}, {0: batch}))
    out = Path(out)
    extra = json.dumps({"config": config.to_dict(), "normalizer": norm.to_dict(),
                        "checkpoint": str(checkpoint)})
    with atomic_path(out) as tmp:
        torch.export.save(program, tmp, extra_files={EXTRA_FILE: extra})
    return out


def check_export(exported: Path | str, checkpoint: Path | str, robot: np.ndarray,
                 state: np.ndarray) -> float:
    """Largest difference (m / rad; m² for a covariance) between the export and the eager
    model on given inputs, over every output.

    ``robot`` / ``state`` in physical units as the exported module takes them; the eager
    side is the training code's path (normalizer, :class:`ResidualGRU`, inverse,
    :func:`~hapticguide.models.gaussian_head.physical`).
    """
    model, config, norm = load_gru(checkpoint)
    groups = config.groups
    sizes = np.cumsum([0, *(len(norm.features[g]) for g in groups)])
    parts = {g: state[..., a:b] for g, a, b in zip(groups, sizes[:-1], sizes[1:], strict=True)}
    state_n = model_state(parts, groups, norm)
    with torch.inference_mode():
        robot_n = norm.transform(robot, registry.BASE)
        eager, spread = model.predict(torch.as_tensor(robot_n, dtype=torch.float32),
                                      torch.as_tensor(state_n, dtype=torch.float32),
                                      config.pred_steps)
        ref = [norm.inverse_transform(eager[..., :3].double().numpy(), registry.PERSON)]
        if spread is not None:
            ref += physical(spread.double().numpy(), norm.scale(registry.PERSON))
        got = torch.export.load(exported).module()(torch.as_tensor(robot, dtype=torch.float32),
                                                   torch.as_tensor(state, dtype=torch.float32))
    got = list(got) if isinstance(got, tuple) else [got]
    if len(got) != len(ref):
        raise ValueError(f"{exported}: {len(got)} outputs, the checkpoint gives {len(ref)}")
    return max(float(np.abs(g.double().numpy() - r).max()) for g, r in zip(got, ref, strict=True))
