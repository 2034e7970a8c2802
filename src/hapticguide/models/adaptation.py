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

:func:`finetune` and :func:`reptile` adapt one model with ``torch.optim.Adam`` (what a
robot does for its user, :meth:`hapticguide.serving.predictor.Predictor.adapt`);
:func:`finetune_stack` and :func:`reptile_stack` do the same for many models at once on the
stacked engine (:mod:`hapticguide.models.stacked_training`), each model with its own data,
layers, seed and Adam state: the adapt stage's hundreds of adaptations in one network.
``tests/test_adapt.py`` checks that the two give the same models.

The normalizer is the model's own (fitted on its training participants): adaptation never
refits it on the new person's data.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from hapticguide.data.features import ModelData
from hapticguide.models import stacked_gru
from hapticguide.models.gru import ResidualGRU
from hapticguide.models.stacked_training import (
    BETAS,
    EPS,
    Job,
    Pool,
    Settings,
    Stack,
    batch_loss,
    stack_size,
)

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


def loss(model: ResidualGRU, d: ModelData) -> float:
    """Mean squared error of the normalized P over all windows of ``d``."""
    model.eval()
    with torch.inference_mode():
        return float(batch_loss(model, d, slice(None), CPU))


def _trainable(model: ResidualGRU, layers: str) -> list[torch.nn.Parameter]:
    if layers not in LAYERS:
        raise ValueError(f"unknown layers {layers!r}; have {list(LAYERS)}")
    chosen = []
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith(LAYERS[layers]))
        if p.requires_grad:
            chosen.append(p)
    return chosen


CPU = torch.device("cpu")


class _Batches:
    """One model's batches as :func:`_steps` draws them: without replacement from
    ``rng.permutation``, a new permutation once the last one is used up."""

    def __init__(self, n: int, batch_size: int, rng: np.random.Generator):
        self.n, self.b, self.rng = n, batch_size, rng
        self.order, self.pos = rng.permutation(n), 0

    def next(self) -> np.ndarray:
        if self.pos >= self.n:
            self.order, self.pos = self.rng.permutation(self.n), 0
        idx = self.order[self.pos:self.pos + self.b]
        self.pos += self.b
        return idx


def _steps(model: ResidualGRU, params: list[torch.nn.Parameter], data: ModelData, steps: int,
           lr: float, batch_size: int, grad_clip: float, rng: np.random.Generator,
           on_step=None) -> None:
    """``steps`` Adam steps on batches drawn without replacement, epoch after epoch, each
    gradient clipped to norm ``grad_clip`` (``train.grad_clip``: as in training)."""
    opt = torch.optim.Adam(params, lr=lr, betas=BETAS, eps=EPS)
    batches = _Batches(len(data.target), batch_size, rng)
    for step in range(1, steps + 1):
        idx = batches.next()
        model.train()
        opt.zero_grad()
        batch_loss(model, data, idx, CPU).backward()
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
        opt.step()
        if on_step is not None:
            on_step(step)


def finetune(model: ResidualGRU, train: ModelData, val: ModelData, *, layers: str,
             max_steps: int, eval_every: int, lr: float, batch_size: int, grad_clip: float,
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

    _steps(work, params, train, max_steps, lr, batch_size, grad_clip,
           np.random.default_rng(seed), check)
    work.load_state_dict(best["state"])
    for p in work.parameters():
        p.requires_grad_(True)
    return Finetuned(work.eval(), best["step"], history, max_steps)


def reptile(model: ResidualGRU, tasks: list[ModelData], *, iterations: int, inner_steps: int,
            meta_lr: float, lr: float, batch_size: int, grad_clip: float,
            seed: int) -> ResidualGRU:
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
        _steps(inner, list(inner.parameters()), task, inner_steps, lr, batch_size, grad_clip,
               rng)
        with torch.no_grad():
            for pm, pi in zip(meta.parameters(), inner.parameters(), strict=True):
                pm.add_(meta_lr * (pi - pm))
    return meta.eval()


def _settings(models: Sequence[ResidualGRU], lr: float, batch_size: int,
              grad_clip: float) -> Settings:
    """The stack settings of an adaptation (no epochs: the callers count steps)."""
    return Settings(hidden=models[0].cell1.hidden_size, lr=lr, batch_size=batch_size,
                    grad_clip=grad_clip, max_epochs=1, patience=1)


def _jobs(trains: Sequence[ModelData], vals: Sequence[ModelData]) -> list[Job]:
    return [Job(0, tr, va) for tr, va in zip(trains, vals, strict=True)]


def _model(like: ResidualGRU, state: dict[str, torch.Tensor]) -> ResidualGRU:
    out = copy.deepcopy(like)
    out.load_state_dict(state)
    return out.eval()


def finetune_stack(models: Sequence[ResidualGRU], trains: Sequence[ModelData],
                   vals: Sequence[ModelData], layers: Sequence[str], seeds: Sequence[int], *,
                   max_steps: int, eval_every: int, lr: float, batch_size: int,
                   grad_clip: float, dev: torch.device = CPU,
                   on_step: Callable[[], None] | None = None) -> list[Finetuned]:
    """``finetune(models[i], trains[i], vals[i], layers=layers[i], seed=seeds[i], ...)`` for
    every ``i``, as one stacked network (consecutive smaller stacks when the models do not
    fit half of the free memory, :func:`~hapticguide.models.stacked_training.stack_size`).
    ``on_step`` is called after every step of a stack (a progress bar)."""
    for tr, va in zip(trains, vals, strict=True):
        if len(tr.target) == 0 or len(va.target) == 0:
            raise ValueError(f"adaptation needs training and validation windows (got "
                             f"{len(tr.target)} and {len(va.target)})")
    for name in layers:
        if name not in LAYERS:
            raise ValueError(f"unknown layers {name!r}; have {list(LAYERS)}")
    s, jobs = _settings(models, lr, batch_size, grad_clip), _jobs(trains, vals)
    size = stack_size(jobs, s, dev)
    if size < len(models):
        return [fit for lo in range(0, len(models), size) for fit in finetune_stack(
            models[lo:lo + size], trains[lo:lo + size], vals[lo:lo + size],
            layers[lo:lo + size], seeds[lo:lo + size], max_steps=max_steps,
            eval_every=eval_every, lr=lr, batch_size=batch_size, grad_clip=grad_clip, dev=dev,
            on_step=on_step)]
    stack = Stack(jobs, s, dev, start=[m.state_dict() for m in models])
    trainable = {k: torch.tensor([k.startswith(LAYERS[name]) for name in layers], device=dev)
                 for k in stacked_gru.NAMES}
    batches = [_Batches(len(tr.target), batch_size, np.random.default_rng(seed))
               for tr, seed in zip(trains, seeds, strict=True)]
    active = torch.ones(len(models), dtype=torch.bool, device=dev)
    history = [[(0, v)] for v in stack.val_loss().tolist()]
    best = [(0, h[0][1], stack.state_dict(i)) for i, h in enumerate(history)]
    for step in range(1, max_steps + 1):
        stack.step(stack.train.batch([b.next() for b in batches], batch_size), active,
                   trainable)
        if on_step is not None:
            on_step()
        if step % eval_every and step != max_steps:
            continue
        for i, v in enumerate(stack.val_loss().tolist()):
            history[i].append((step, v))
            if v < best[i][1]:
                best[i] = (step, v, stack.state_dict(i))
    return [Finetuned(_model(m, state), step, history[i], max_steps)
            for i, (m, (step, _, state)) in enumerate(zip(models, best, strict=True))]


def reptile_stack(models: Sequence[ResidualGRU], tasks: Sequence[Sequence[ModelData]],
                  seeds: Sequence[int], *, iterations: int, inner_steps: int, meta_lr: float,
                  lr: float, batch_size: int, grad_clip: float, dev: torch.device = CPU,
                  on_step: Callable[[], None] | None = None) -> list[ResidualGRU]:
    """``reptile(models[i], tasks[i], seed=seeds[i], ...)`` for every ``i``, as one stacked
    network (each model draws its own tasks and batches from its own generator).
    ``on_step`` is called after every inner step."""
    if any(not t for t in tasks):
        raise ValueError("reptile needs at least one training task")
    rngs = [np.random.default_rng(seed) for seed in seeds]
    firsts = [t[0] for t in tasks]
    stack = Stack(_jobs(firsts, firsts), _settings(models, lr, batch_size, grad_clip), dev,
                  start=[m.state_dict() for m in models])
    meta = {k: v.clone() for k, v in stack.w.items()}
    active = torch.ones(len(models), dtype=torch.bool, device=dev)
    for _ in range(iterations):
        chosen = [t[int(rng.integers(len(t)))] for t, rng in zip(tasks, rngs, strict=True)]
        stack.train = Pool(chosen, dev)
        stack.w = {k: v.clone() for k, v in meta.items()}
        stack.reset_adam()
        batches = [_Batches(len(c.target), batch_size, rng)
                   for c, rng in zip(chosen, rngs, strict=True)]
        for _ in range(inner_steps):
            stack.step(stack.train.batch([b.next() for b in batches], batch_size), active)
            if on_step is not None:
                on_step()
        for k in meta:
            meta[k].add_(meta_lr * (stack.w[k] - meta[k]))
    stack.w = meta
    return [_model(m, stack.state_dict(i)) for i, m in enumerate(models)]
