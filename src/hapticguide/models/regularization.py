"""Per-model regularization of the residual GRU's training, and its random draws.

None of it is in the paper (which trains unregularized for a fixed 500 epochs); all of it
is off by default-zero values, so zeros reproduce the paper's training exactly:

* ``weight_decay``: decoupled weight decay (AdamW: every weight shrinks by
  ``lr * weight_decay`` of itself before each Adam step, biases included);
* ``dropout``: dropout between the two GRU cells (on cell 1's output as cell 2's input),
  on every step, encoder and decoder, training only;
* ``state_dropout`` / ``state_noise``: per state column (P, H, D features on the observed
  ticks), inverted dropout and additive Gaussian noise (normalized units) of the
  observed inputs, ``x' = (x + noise) * keep / (1 - p)``; what the cell reads and the
  residual base are the same perturbed values, as if the window had been recorded so.

The stacked engine (:mod:`hapticguide.models.stacked_training`) and its one-model
reference draw from one generator per model seeded by the model's seed
(:func:`generator`), in the same order per batch (:func:`draw`), so a stack with
regularization still equals its models trained one by one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

#: offset of the regularization draws' seed, so they are not the stream that initialised
#: the weights (``torch.manual_seed(seed)``)
STREAM = 0x5EED_0000


@dataclass(frozen=True)
class Regularization:
    """One model's regularization; every value zero: none."""

    weight_decay: float = 0.0
    dropout: float = 0.0
    state_dropout: tuple[float, ...] = ()  # per state column; empty: none
    state_noise: tuple[float, ...] = ()  # per state column (std); empty: none

    def __post_init__(self) -> None:
        for name, values in (("dropout", (self.dropout,)), ("state_dropout",
                                                            self.state_dropout)):
            if any(not 0.0 <= p < 1.0 for p in values):
                raise ValueError(f"{name} must be in [0, 1), got {values}")
        if self.weight_decay < 0 or any(s < 0 for s in self.state_noise):
            raise ValueError("weight_decay and state_noise must not be negative")

    @property
    def stochastic(self) -> bool:
        """Whether training draws random numbers for this model (dropout or noise)."""
        return self.dropout > 0 or any(self.state_dropout) or any(self.state_noise)


class Draw(NamedTuple):
    """One batch's perturbation of one model, batch-major (the reference's layout)."""

    state: torch.Tensor | None  # (n, obs, n_state): the perturbed observed state
    h1_keep: torch.Tensor | None  # (n, steps, hidden): 0 or 1 / (1 - dropout)


def generator(seed: int) -> torch.Generator:
    """The generator of one model's regularization draws."""
    return torch.Generator().manual_seed(STREAM + seed)


def _keep(p: torch.Tensor | float, shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    """Inverted-dropout multipliers: 0 with probability ``p``, else ``1 / (1 - p)``."""
    keep = 1.0 - torch.as_tensor(p, dtype=torch.float32)
    return (torch.rand(shape, generator=gen) < keep).float() / keep


def draw(reg: Regularization, gen: torch.Generator, state: torch.Tensor, steps: int,
         hidden: int) -> Draw:
    """The perturbation of one batch: ``state (n, obs, n_state)`` is the batch's observed
    state (CPU, float32), ``steps`` the cell steps of a window. Draws noise, then the
    state's dropout, then the between-cell dropout, each only where it is non-zero."""
    n = state.shape[0]
    out = None
    if any(reg.state_noise):
        std = torch.tensor(reg.state_noise, dtype=torch.float32)
        out = state + torch.randn(state.shape, generator=gen) * std
    if any(reg.state_dropout):
        p = torch.tensor(reg.state_dropout, dtype=torch.float32)
        out = (state if out is None else out) * _keep(p, tuple(state.shape), gen)
    h1_keep = _keep(reg.dropout, (n, steps, hidden), gen) if reg.dropout > 0 else None
    return Draw(out, h1_keep)
