"""The Gaussian head fitted on a frozen point model, instead of a second network trained by NLL.

Why: training the Gaussian-head models end to end (a second stack of every fold and seed)
doubles the ``train`` stages' time; ``train.gaussian_head: frozen`` makes them with this
module instead, in seconds. It is not the default: on every fold's validation windows its
NLL is worse in 7 of 8 (protocol, variant) stages, by 0.04 on average
(``reports/experiments/frozen_head``). A point model's decoder feeds back its own mean, so
given its weights the hidden states of cell 2 that a spread layer would read are fixed.
They are computed once on the model's training and validation windows
(:func:`hidden_states`), and only the ``Linear(hidden, 4)`` spread layer
(:mod:`hapticguide.models.gaussian_head`) is fitted, by the same NLL
(:func:`hapticguide.models.gaussian_head.nll`) with the mean fixed to the point model's:
a linear model of 260 weights on precomputed features, fitted by full-batch Adam.

Models are fitted one after another, not as one batched stack: a model's rows (its
windows times 12 ticks, about 30 000) already make each product large, so batching saves
no per-call overhead, while autograd's batched weight gradient (``x^T @ d_spread`` of a
``torch.bmm``) takes a slow transposed path and a stack runs until its slowest model
stops. On seen R's 15 models the stack took 8.5 s, the loop 4.0 s, and the loop on
``nn.functional.linear`` (whose gradient ``d_spread^T @ x`` is the fast product) 3-5 s a
stage, hidden states included (``reports/experiments/frozen_head/README.md``).

The result is an ordinary ``ResidualGRU(gaussian=True)`` state dict: the point model's GRU
and mean head, unchanged (so its mean, MSE and MDE are the point model's exactly), and the
fitted ``spread`` layer, so checkpoints, :func:`hapticguide.models.fold_model.predict_gaussian`,
serving and export read it as they read a jointly trained one.

Selection uses the validation windows only: the initial head (step 0) and the head after
every Adam step are scored on them, the best is kept, and a model stops after
:attr:`HeadFit.patience` steps without a better validation NLL. The initial head is the
maximum-likelihood *constant* Gaussian of the training residuals (zero weights; biases the
log SDs and the correlation of the residuals about the fixed mean), so the fitted head is
never worse on validation than a spread that ignores the input. Nothing is random: full
batches and a fixed start make the fit deterministic, with no seed to pass.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import torch
from torch import nn

from hapticguide.data.features import ModelData
from hapticguide.models import gaussian_head
from hapticguide.models.gru import ResidualGRU
from hapticguide.models.stacked_training import BETAS, EPS, Trained

CPU = torch.device("cpu")


@dataclass(frozen=True)
class HeadFit:
    """The head fit's optimisation: full-batch Adam at ``lr`` for at most ``max_steps``
    steps, stopped ``patience`` steps after the best validation NLL.

    The defaults were compared on the validation NLL of seen R and unseen R+H+D (lr 0.01,
    0.02, 0.05, 0.1): the validation NLL is best within tens of steps (the hidden states
    of a point model's own training windows promise it smaller errors than new sessions
    show, so a longer fit sharpens the head past what validation supports); 0.05 was
    within 0.03 of the best on both, and no stage's fit reached ``max_steps``."""

    lr: float = 0.05
    max_steps: int = 500
    patience: int = 30


def point_model(state_dict: Mapping[str, torch.Tensor], d: ModelData) -> ResidualGRU:
    """The point model of ``state_dict`` (its own compact weights) for inputs shaped as
    ``d``'s, in eval mode."""
    hidden = state_dict["cell1.weight_hh"].shape[1]
    model = ResidualGRU(d.robot.shape[-1], d.state.shape[-1], hidden)
    model.load_state_dict(state_dict)
    return model.eval()


def hidden_states(state_dict: Mapping[str, torch.Tensor], d: ModelData,
                  dev: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(h2 (n, pred, hidden), mean (n, pred, 3))`` of the point model on ``d``: the
    hidden states of cell 2 a spread layer reads at each predicted tick, and the predicted
    P. Computed by :meth:`ResidualGRU.predict` itself with an identity as its spread
    layer, so they are exactly what the Gaussian model's layer will see (under
    ``no_grad``, not ``inference_mode``: the fit differentiates products with them)."""
    model = point_model(state_dict, d).to(dev)
    model.spread = nn.Identity()
    with torch.no_grad():
        out, h2 = model.predict(torch.as_tensor(d.robot, dtype=torch.float32, device=dev),
                                torch.as_tensor(d.state, dtype=torch.float32, device=dev),
                                d.target.shape[1])
    return h2, out[..., :3]


@dataclass(frozen=True)
class Rows:
    """One model's (window, tick) rows of one split: the hidden states of cell 2 ``x (rows,
    hidden)``, the point model's predicted P ``mean (rows, 3)`` and the true P ``target
    (rows, 3)``, normalized."""

    x: torch.Tensor
    mean: torch.Tensor
    target: torch.Tensor

    @classmethod
    def of_model(cls, state_dict: Mapping[str, torch.Tensor], d: ModelData,
                 dev: torch.device) -> Rows:
        """The rows of point model ``state_dict`` on windows ``d``."""
        h2, mean = hidden_states(state_dict, d, dev)
        target = torch.as_tensor(d.target, dtype=torch.float32, device=dev)
        return cls(h2.reshape(-1, h2.shape[-1]), mean.reshape(-1, 3), target.reshape(-1, 3))

    def nll(self, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """The mean NLL over the rows (over windows and ticks, as the training loss
        averages it) under the spread layer ``weight (4, hidden)``, ``bias (4,)``."""
        return torch.mean(gaussian_head.nll(self.mean, nn.functional.linear(self.x, weight, bias),
                                            self.target))

    def constant_head(self) -> torch.Tensor:
        """The bias ``(4,)`` of the maximum-likelihood constant Gaussian of the residuals
        about the fixed mean: log RMS of x, y and yaw, and the x-y correlation (as ``a``,
        ``rho = RHO_MAX tanh(a)``)."""
        r = self.target - self.mean
        sd = (r * r).mean(dim=0).clamp_min(1e-12).sqrt()
        rho = (r[:, 0] * r[:, 1]).mean() / (sd[0] * sd[1])
        a = torch.atanh((rho / gaussian_head.RHO_MAX).clamp(-0.99, 0.99))
        return torch.stack([sd[0].log(), sd[1].log(), a, sd[2].log()])


def fit_frozen_heads(states: Sequence[Mapping[str, torch.Tensor]],
                     data: Sequence[tuple[ModelData, ModelData]], fit: HeadFit = HeadFit(),
                     dev: torch.device = CPU) -> list[Trained]:
    """A Gaussian head for each trained point model.

    ``states``: each point model's own ``ResidualGRU.state_dict()`` (a point stack's
    :attr:`Trained.state_dict`); ``data``: its ``(train, val)`` windows, in its own state
    columns (a :class:`~hapticguide.models.stacked_training.Job`'s ``train``/``val``).
    Returns one :class:`Trained` per model, in order, as :func:`fit_spread` gives it, its
    ``state_dict`` the point weights plus the fitted spread layer (a
    ``ResidualGRU(gaussian=True)`` state dict)."""
    out = []
    for sd, (train, val) in zip(states, data, strict=True):
        head = fit_spread(Rows.of_model(sd, train, dev), Rows.of_model(sd, val, dev), fit)
        out.append(replace(head, state_dict={**sd, **head.state_dict}))
    return out


def fit_spread(train: Rows, val: Rows, fit: HeadFit = HeadFit()) -> Trained:
    """Fit a spread layer on the ``train`` rows, selected on the ``val`` rows.

    Returns its ``state_dict`` (``spread.weight``/``spread.bias``, CPU), the kept and last
    Adam step (``best_epoch``, ``stop_epoch``; 0: the constant head was best), the kept
    head's validation NLL, and the training and validation NLL of the head at every step
    from 0 to ``stop_epoch``."""
    weight = train.x.new_zeros(gaussian_head.SPREAD, train.x.shape[-1], requires_grad=True)
    bias = train.constant_head().requires_grad_(True)
    opt = torch.optim.Adam([weight, bias], lr=fit.lr, betas=BETAS, eps=EPS)
    best_loss, best_step, best = math.inf, 0, (weight.detach().clone(), bias.detach().clone())
    train_loss: list[float] = []
    val_loss: list[float] = []
    for step in range(fit.max_steps + 1):
        loss = train.nll(weight, bias)
        with torch.no_grad():
            v = float(val.nll(weight, bias))
        train_loss.append(float(loss.detach()))
        val_loss.append(v)
        if v < best_loss:
            best_loss, best_step = v, step
            best = (weight.detach().clone(), bias.detach().clone())
        if step - best_step >= fit.patience or step == fit.max_steps:
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
    return Trained({"spread.weight": best[0].cpu(), "spread.bias": best[1].cpu()}, best_step,
                   best_loss, step, "patience" if step - best_step >= fit.patience
                   else "max_epochs", train_loss, val_loss)
