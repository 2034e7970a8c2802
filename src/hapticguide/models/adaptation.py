"""Few-shot adaptation of a trained GRU to one person: fine-tuning and a meta-learned start.

A guide robot meets new users all the time, and the first minutes of walking with each are
data. Two ways to use them, both ours (the paper has none; the authors' follow-up work on
fast user adaptation motivates them):

* :func:`finetune` a few Adam steps on the person's windows, of the output layer only
  (``head``), of the second GRU cell and the output layer (``last``), or of every weight
  (``all``). The validation loss is measured before the first step and every
  ``eval_every`` steps, and the best weights are kept, the unadapted ones included: on its
  validation windows an adapted model is never worse than the one it started from.
* :func:`reptile`: a starting point meta-learned (Reptile: repeatedly adapt to one
  training participant, then move the weights part of the way towards the adapted ones) on
  the training participants only, from which :func:`finetune` then adapts all weights.

The normalizer is the model's own (fitted on its training participants): adaptation never
refits it on the new person's data.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from hapticguide.data.features import ModelData
from hapticguide.models.gru import ResidualGRU
from hapticguide.models.stacked_training import BETAS, EPS

#: parameters each fine-tuning method updates (prefixes of the state-dict names)
LAYERS = {"head": ("head.",), "last": ("cell2.", "head."), "all": ("",)}


@dataclass(frozen=True)
class Finetuned:
    """Result of :func:`finetune`."""

    model: ResidualGRU  # the kept weights (a copy; the input model is not changed)
    best_step: int  # 0: the unadapted weights were best on validation
    val_loss: list[tuple[int, float]]  # (step, loss) at every validation
    steps: int  # steps taken


def holdout_split(start_ns: np.ndarray, end_ns: np.ndarray,
                  val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the adaptation (train) and validation windows of one recording.

    The last ``val_fraction`` of the windows by start time (at least one) validate; the
    windows that end before the first of them starts train. Windows in between share ticks
    with the validation windows and are used for neither.
    """
    order = np.argsort(start_ns, kind="stable")
    val = order[-max(1, round(val_fraction * len(order))):]
    train = order[end_ns[order] < start_ns[val].min()]
    return train, val


def _mse(model: ResidualGRU, d: ModelData, idx: np.ndarray | slice) -> torch.Tensor:
    def t(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a[idx], dtype=torch.float32)

    out = model(t(d.robot), t(d.state), d.target.shape[1])
    return torch.mean((out[..., :3] - t(d.target)) ** 2)


def loss(model: ResidualGRU, d: ModelData) -> float:
    """Mean squared error of the normalized P over all windows of ``d``."""
    model.eval()
    with torch.inference_mode():
        return float(_mse(model, d, slice(None)))


def _trainable(model: ResidualGRU, layers: str) -> list[torch.nn.Parameter]:
    if layers not in LAYERS:
        raise ValueError(f"unknown layers {layers!r}; have {list(LAYERS)}")
    chosen = []
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith(LAYERS[layers]))
        if p.requires_grad:
            chosen.append(p)
    return chosen


#: gradient-norm clip of every adaptation step (the paper's training clip)
GRAD_CLIP = 5.0


def _steps(model: ResidualGRU, params: list[torch.nn.Parameter], data: ModelData, steps: int,
           lr: float, batch_size: int, rng: np.random.Generator,
           on_step=None) -> None:
    """``steps`` Adam steps on batches drawn without replacement, epoch after epoch."""
    opt = torch.optim.Adam(params, lr=lr, betas=BETAS, eps=EPS)
    n = len(data.target)
    order = rng.permutation(n)
    pos = 0
    for step in range(1, steps + 1):
        if pos >= n:
            order, pos = rng.permutation(n), 0
        idx = order[pos:pos + batch_size]
        pos += batch_size
        model.train()
        opt.zero_grad()
        _mse(model, data, idx).backward()
        torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP)
        opt.step()
        if on_step is not None:
            on_step(step)


def finetune(model: ResidualGRU, train: ModelData, val: ModelData, *, layers: str,
             max_steps: int, eval_every: int, lr: float, batch_size: int,
             seed: int) -> Finetuned:
    """Adapt a copy of ``model`` on ``train``; keep the weights best on ``val``."""
    if len(train.target) == 0 or len(val.target) == 0:
        raise ValueError(f"adaptation needs training and validation windows (got "
                         f"{len(train.target)} and {len(val.target)})")
    torch.manual_seed(seed)
    work = copy.deepcopy(model)
    params = _trainable(work, layers)
    history = [(0, loss(work, val))]
    best = {"step": 0, "loss": history[0][1], "state": copy.deepcopy(work.state_dict())}

    def check(step: int) -> None:
        if step % eval_every and step != max_steps:
            return
        v = loss(work, val)
        history.append((step, v))
        if v < best["loss"]:
            best.update(step=step, loss=v, state=copy.deepcopy(work.state_dict()))

    _steps(work, params, train, max_steps, lr, batch_size, np.random.default_rng(seed), check)
    work.load_state_dict(best["state"])
    for p in work.parameters():
        p.requires_grad_(True)
    return Finetuned(work.eval(), best["step"], history, max_steps)


def reptile(model: ResidualGRU, tasks: list[ModelData], *, iterations: int, inner_steps: int,
            meta_lr: float, lr: float, batch_size: int, seed: int) -> ResidualGRU:
    """A meta-learned start for :func:`finetune` (all weights), from ``model``.

    ``tasks``: one entry per training participant and draw (its windows of a few sessions);
    iteration ``i`` adapts a copy to ``tasks[order[i]]`` for ``inner_steps`` steps and moves
    the meta weights ``meta_lr`` of the way towards it. Returns a new model.
    """
    if not tasks:
        raise ValueError("reptile needs at least one training task")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    meta = copy.deepcopy(model)
    for _ in range(iterations):
        task = tasks[int(rng.integers(len(tasks)))]
        inner = copy.deepcopy(meta)
        _steps(inner, list(inner.parameters()), task, inner_steps, lr, batch_size, rng)
        with torch.no_grad():
            for pm, pi in zip(meta.parameters(), inner.parameters(), strict=True):
                pm.add_(meta_lr * (pi - pm))
    return meta.eval()
