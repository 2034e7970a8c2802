"""The paper's residual two-layer GRU sequence-to-sequence model (paper §III-B).

``Input^t = R^t ⊕ S^t`` with ``S = P ⊕ H ⊕ D`` (only the variant's modalities), two stacked
GRU cells (hidden 64), a linear layer to the change ``C^t``, and the residual
``Output^t = C^t + S^t`` (the slice that drops R). One set of weights serves encoder and
decoder: ticks ``0 .. obs-1`` are encoded on observed data, the output at the last observed
tick is the prediction of tick ``obs``, and ticks ``obs .. obs+pred-2`` are decoded feeding
the known robot data R and the model's own previous output for P, H, D.

Written as two ``nn.GRUCell`` stepped per tick, literally as the paper's equations (3)-(7).
A fused ``nn.GRU(num_layers=2)`` encoder was measured slower on this CPU for the batch
sizes used here (per-call overhead of single-step decoding dominates); see
``bench/results/train.json``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from hapticguide.data.normalize import MinMaxNormalizer
from hapticguide.models.checkpoints import (
    CheckpointError,
    load_weights,
    read_checkpoint,
    save_checkpoint,
)
from hapticguide.models.gaussian_head import SPREAD


class ResidualGRU(nn.Module):
    """Residual 2-layer GRU over ``n_robot`` known and ``n_state`` predicted features; with
    ``gaussian``, a second head giving each predicted tick's spread
    (:mod:`hapticguide.models.gaussian_head`). The spread head is made after the others,
    so a seed gives both kinds of model the same initial GRU and mean head."""

    def __init__(self, n_robot: int, n_state: int, hidden: int = 64, gaussian: bool = False):
        super().__init__()
        self.n_robot, self.n_state, self.hidden = n_robot, n_state, hidden
        self.cell1 = nn.GRUCell(n_robot + n_state, hidden)
        self.cell2 = nn.GRUCell(hidden, hidden)
        self.head = nn.Linear(hidden, n_state)
        self.spread = nn.Linear(hidden, SPREAD) if gaussian else None

    @property
    def gaussian(self) -> bool:
        return self.spread is not None

    def forward(self, robot: torch.Tensor, state_obs: torch.Tensor, pred: int,
                h1_keep: torch.Tensor | None = None) -> torch.Tensor:
        """Predict ``pred`` future states (the mean path; :meth:`predict` adds the spread).

        ``robot``: ``(B, obs + pred, n_robot)``, known for all ticks (the last one unused);
        ``state_obs``: ``(B, obs, n_state)`` observed P ⊕ H ⊕ D. Returns ``(B, pred, n_state)``:
        the states of ticks ``obs .. obs + pred - 1``. ``h1_keep`` ``(B, obs + pred - 1,
        hidden)``: training only, dropout multipliers of cell 1's output as cell 2's input
        (:mod:`hapticguide.models.regularization`).
        """
        return self.predict(robot, state_obs, pred, h1_keep)[0]

    def predict(self, robot: torch.Tensor, state_obs: torch.Tensor, pred: int,
                h1_keep: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The states of :meth:`forward` and, with the Gaussian head, its raw outputs
        ``(B, pred, 4)`` (else ``None``)."""
        b, obs = state_obs.shape[0], state_obs.shape[1]
        h1 = state_obs.new_zeros(b, self.hidden)
        h2 = state_obs.new_zeros(b, self.hidden)
        y = state_obs[:, 0]
        outputs, spreads = [], []
        for t in range(obs + pred - 1):
            s = state_obs[:, t] if t < obs else y  # observed data, then own predictions
            h1 = self.cell1(torch.cat([robot[:, t], s], dim=-1), h1)
            h2 = self.cell2(h1 if h1_keep is None else h1 * h1_keep[:, t], h2)
            y = self.head(h2) + s  # residual: the network models the change
            if t >= obs - 1:
                outputs.append(y)
                if self.spread is not None:
                    spreads.append(self.spread(h2))
        return (torch.stack(outputs, dim=1),
                torch.stack(spreads, dim=1) if spreads else None)


class PackedGRU(nn.Module):
    """One-tensor interface for serving (MLflow pyfunc, exports).

    Input ``(B, obs + pred, n_robot + n_state)``: normalized R on every tick and the
    normalized state on the observed ticks (the state columns of later ticks are ignored).
    Output ``(B, pred, n_state)``.
    """

    def __init__(self, model: ResidualGRU, obs: int, pred: int):
        super().__init__()
        self.model, self.obs, self.pred = model, obs, pred

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = self.model.n_robot
        return self.model(x[..., :n], x[:, : self.obs, n:], self.pred)


@dataclass(frozen=True)
class GRUConfig:
    """What a GRU checkpoint says of its network and its inputs: the one record training
    writes and the predictor, the export and the MLflow model read."""

    modality: str  #: the variant (:func:`hapticguide.registry.variant`)
    n_robot: int  #: robot features per tick
    n_state: int  #: state features per observed tick (its groups, concatenated)
    hidden: int
    obs_steps: int
    pred_steps: int
    tick_hz: float
    groups: tuple[str, ...]  #: the state groups in input order (P first)
    #: a Gaussian head (:mod:`hapticguide.models.gaussian_head`); absent in older files
    gaussian: bool = False

    def to_dict(self) -> dict[str, Any]:
        """The checkpoint's ``config`` (plain types: a checkpoint loads without code)."""
        return {**asdict(self), "groups": list(self.groups)}

    @classmethod
    def from_dict(cls, config: Mapping[str, Any]) -> GRUConfig:
        """Raises ``KeyError`` / ``TypeError`` naming what is missing or extra."""
        return cls(**{**config, "groups": tuple(config["groups"])})


def save_gru(path: Path | str, model: ResidualGRU, config: GRUConfig, norm: MinMaxNormalizer,
             info: dict) -> Path:
    """A GRU checkpoint: weights, model config, its fold's normalizer, training info."""
    return save_checkpoint({"state_dict": {k: v.cpu() for k, v in model.state_dict().items()},
                            "config": config.to_dict(), "normalizer": norm.to_dict(),
                            "info": info}, path)


def load_gru(path: Path | str) -> tuple[ResidualGRU, GRUConfig, MinMaxNormalizer]:
    """Model (eval mode), config and normalizer of a GRU checkpoint.

    Raises :class:`CheckpointError` (one line naming the file) for a file that is not one."""
    ckpt = read_checkpoint(path, "hapticguide GRU", ("config", "state_dict", "normalizer"))
    try:
        cfg = GRUConfig.from_dict(ckpt["config"])
    except (KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: the GRU checkpoint's config does not fit: {err}"
                              ) from None
    model = ResidualGRU(cfg.n_robot, cfg.n_state, cfg.hidden, cfg.gaussian)
    load_weights(model, ckpt, path, "GRU")
    return model.eval(), cfg, MinMaxNormalizer.from_dict(ckpt["normalizer"])
