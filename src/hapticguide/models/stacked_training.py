"""Train many residual GRUs at once: every fold and seed of a variant as one stacked network.

Each model of the stack keeps the semantics of training it alone
(:func:`train_one`, the one-model reference: eager ``ResidualGRU``, ``torch.optim.Adam``,
``clip_grad_norm_``):

* its own initial weights (``torch.manual_seed(seed)`` then ``ResidualGRU(...)``), its own
  data order (``numpy.random.default_rng(seed).permutation`` every epoch) and batches of
  ``batch_size`` windows, the last batch of an epoch smaller;
* its own Adam state and step count, its own gradient-norm clip (the norm over *its*
  weights, not over the stack);
* its own validation loss after every epoch, its own learning rate, multiplied by
  ``lr_factor`` when that loss has not improved for more than ``lr_patience`` epochs (the
  rule of ``torch.optim.lr_scheduler.ReduceLROnPlateau`` with ``threshold=0``, which the
  reference uses), its own best epoch, and its own early stop (``patience`` epochs
  without improvement, at most ``max_epochs``).

Each model has its own regularization (:class:`~hapticguide.models.regularization.Regularization`:
decoupled weight decay, between-cell dropout, dropout and noise of its observed inputs;
none by default), drawn from its own generator as the reference draws it. Models of
different variants (inputs) share one stack: a model's state features sit at its
:attr:`Job.columns` of the stack's state input, and the columns it lacks hold zeros, as
do the weights that would read or write them (its input weights' columns, its head's
rows). Those zeros stay exactly zero through training (their inputs and gradients are
exactly zero), so each model computes what it would alone; only the order of the
batched products' sums can round differently.

Models whose training sets differ in size take different numbers of steps per epoch: a
model that has finished its epoch sits out the remaining steps (its rows are padding, its
Adam state untouched). A model that stops leaves the stack at the end of that epoch, so
the remaining ones run on a smaller, cheaper stack. ``tests/test_stacked_training.py``
checks that a stack equals its models trained one by one, step for step.

Memory: a stack needs about :func:`bytes_per_model` per model for one training step; when
``M`` of them would take more than half of the free memory (host RAM, or the CUDA device's),
the models are trained in consecutive smaller stacks and a message says so. No model is
dropped.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from hapticguide import registry
from hapticguide.data.features import ModelData
from hapticguide.models import adam_kernel, gaussian_head, stacked_gru
from hapticguide.models.gru import ResidualGRU
from hapticguide.models.regularization import Regularization, draw, generator

BETAS = (0.9, 0.999)  # torch.optim.Adam defaults, as the reference uses
EPS = 1e-8
CLIP_EPS = 1e-6  # torch.nn.utils.clip_grad_norm_'s
VAL_CHUNK = 1024  # validation windows per model and forward pass


@dataclass
class Job:
    """One model to train: its seed, its training and validation windows, its
    regularization, and where its state features sit in the stack's state input
    (``None``: its own columns ``0 .. n_state - 1``; P, the target, always first)."""

    seed: int
    train: ModelData
    val: ModelData
    reg: Regularization = field(default_factory=Regularization)
    columns: tuple[int, ...] | None = None

    def state_columns(self) -> tuple[int, ...]:
        """The stack columns of this model's state features, in its own order."""
        own = self.train.state.shape[-1]
        cols = tuple(range(own)) if self.columns is None else tuple(self.columns)
        if len(cols) != own or cols[:3] != (0, 1, 2) or len(set(cols)) != own:
            raise ValueError(f"job {self.seed}: columns {cols} do not place its {own} state "
                             f"features (distinct, {registry.PERSON} first at 0, 1, 2)")
        return cols


@dataclass
class Settings:
    """The optimisation settings every model of a stack shares."""

    hidden: int
    lr: float
    batch_size: int
    grad_clip: float
    max_epochs: int
    patience: int
    lr_factor: float = 1.0  # 1: constant learning rate
    lr_patience: int = 0
    #: the Gaussian head and its NLL (:mod:`hapticguide.models.gaussian_head`), else the
    #: paper's point model and MSE
    gaussian: bool = False


def settings_of(tp) -> Settings:
    """The :class:`Settings` of a ``train`` params section."""
    return Settings(hidden=tp.hidden, lr=tp.lr, batch_size=tp.batch_size,
                    grad_clip=tp.grad_clip, max_epochs=tp.max_epochs, patience=tp.patience,
                    lr_factor=tp.lr_factor, lr_patience=tp.lr_patience)


@dataclass
class Trained:
    """One trained model: its best epoch's weights and its history."""

    state_dict: dict[str, torch.Tensor]
    best_epoch: int
    best_val_loss: float
    stop_epoch: int  # last epoch trained (0-based)
    stopped_by: str  # "patience" or "max_epochs"
    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)


def deterministic_kernels(dev: torch.device) -> None:
    """Deterministic kernels for training on ``dev``, process-wide.

    On CUDA: ``torch.use_deterministic_algorithms`` and the fixed cuBLAS workspace it
    needs (PyTorch's reproducibility notes). On the CPU every operator the stacked engine
    runs (batched products, the compiled gate and Adam loops, elementwise operators) is
    deterministic for a fixed thread count already, and the switch would cost 1.7 s of
    start-up per stage (it imports ``torch._inductor`` to set a compiler flag we never
    use); ``tests/test_train.py`` checks that a rerun is bit-identical."""
    if dev.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True)


def initial_weights(n_robot: int, n_state: int, hidden: int, seed: int,
                    gaussian: bool = False) -> ResidualGRU:
    """The reference's initialisation: ``torch.manual_seed(seed)``, then the module."""
    torch.manual_seed(seed)
    return ResidualGRU(n_robot, n_state, hidden, gaussian)


def bytes_per_model(job: Job, batch_size: int, hidden: int) -> int:
    """Approximate float32 bytes one model of a stack occupies: its windows (kept on the
    device) and the activations of its largest pass (a training batch, or a validation
    chunk, whose forward keeps the same tape)."""
    steps, n_robot = job.train.robot.shape[1:]
    n_state = job.train.state.shape[-1]
    window = steps * n_robot + job.train.state[0].size + job.train.target[0].size
    # tape: inputs, two hidden sequences, 6H of gates; backward: 4 x 3H gate gradients
    per_row = steps * (n_robot + 2 * n_state + 2 * hidden + 4 * hidden + 12 * hidden)
    rows = max(batch_size, min(VAL_CHUNK, len(job.val)))
    return 4 * (window * (len(job.train) + len(job.val)) + 2 * rows * per_row)


def free_bytes(dev: torch.device) -> int:
    if dev.type == "cuda":
        return int(torch.cuda.mem_get_info(dev)[0])
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def stack_size(jobs: Sequence[Job], s: Settings, dev: torch.device) -> int:
    """How many models one stack holds within half of the free memory (at least one)."""
    need = max(bytes_per_model(j, s.batch_size, s.hidden) for j in jobs)
    return max(1, min(len(jobs), free_bytes(dev) // 2 // need))


def _embed(sd: Mapping[str, torch.Tensor], cols: tuple[int, ...], width: int,
           n_robot: int) -> dict[str, torch.Tensor]:
    """A model's ``state_dict`` in a stack of ``width`` state columns: its state weights at
    ``cols``, zeros elsewhere."""
    out = {k: v.detach().float() for k, v in sd.items()}
    if cols == tuple(range(width)):
        return out
    idx = torch.tensor(cols)
    w_ih = out["cell1.weight_ih"]
    full = w_ih.new_zeros(w_ih.shape[0], n_robot + width)
    full[:, :n_robot] = w_ih[:, :n_robot]
    full[:, n_robot + idx] = w_ih[:, n_robot:]
    head_w = out["head.weight"].new_zeros(width, out["head.weight"].shape[1])
    head_w[idx] = out["head.weight"]
    head_b = out["head.bias"].new_zeros(width)
    head_b[idx] = out["head.bias"]
    return {**out, "cell1.weight_ih": full, "head.weight": head_w, "head.bias": head_b}


def _compact(sd: dict[str, torch.Tensor], cols: tuple[int, ...],
             n_robot: int) -> dict[str, torch.Tensor]:
    """The inverse of :func:`_embed`: the model's own ``ResidualGRU.state_dict()``."""
    if cols == tuple(range(sd["head.bias"].shape[0])):
        return sd
    idx = torch.tensor(cols)
    w_ih = sd["cell1.weight_ih"]
    return {**sd, "cell1.weight_ih": torch.cat([w_ih[:, :n_robot], w_ih[:, n_robot + idx]], 1),
            "head.weight": sd["head.weight"][idx], "head.bias": sd["head.bias"][idx]}


class Stack:
    """Weights, Adam state and data of the models still training, on one device."""

    def __init__(self, jobs: Sequence[Job], s: Settings, dev: torch.device,
                 start: Sequence[Mapping[str, torch.Tensor]] | None = None):
        """``start``: each model's initial ``state_dict`` (adaptation); by default the
        reference's initialisation from the job's seed."""
        self.s, self.dev = s, dev
        self.n_robot = jobs[0].train.robot.shape[-1]
        self.columns = [j.state_columns() for j in jobs]
        width = max(max(c) for c in self.columns) + 1
        if start is None:
            start = [initial_weights(self.n_robot, len(c), s.hidden, j.seed,
                                     s.gaussian).state_dict()
                     for j, c in zip(jobs, self.columns, strict=True)]
        start = [_embed(m, c, width, self.n_robot)
                 for m, c in zip(start, self.columns, strict=True)]
        self.names = stacked_gru.names(start[0])
        self.gaussian = self.names != stacked_gru.NAMES
        self.w = {k: torch.stack([m[k] for m in start]).to(dev) for k in self.names}
        self.lr = torch.full((len(jobs),), s.lr, dtype=torch.float64, device=dev)
        self.weight_decay = torch.tensor([j.reg.weight_decay for j in jobs],
                                         dtype=torch.float64, device=dev)
        self.regs = [j.reg for j in jobs]
        self.gens = [generator(j.seed) if j.reg.stochastic else None for j in jobs]
        # index tensors of the stochastic models' state columns, made once, not per step
        self.column_index = {i: torch.tensor(c, device=dev)
                             for i, (c, g) in enumerate(zip(self.columns, self.gens,
                                                            strict=True)) if g is not None}
        self.reset_adam()
        self.slots = list(range(len(jobs)))  # job index of each row of the stack
        self.train = Pool([j.train for j in jobs], dev, self.columns, width)
        self.val = Pool([j.val for j in jobs], dev, self.columns, width)
        self.ws = stacked_gru.Workspace()  # training steps
        self.ws_val = stacked_gru.Workspace()

    def reset_adam(self) -> None:
        """A fresh Adam state for every model (as a new ``torch.optim.Adam``).

        The moments are flat, ``(M, parameters)`` in :attr:`names` order, so
        the clip and update are one pass over one block (:mod:`adam_kernel`); per weight
        tensor they were 130 small operators, 3.5 ms of a 20 ms step at M = 5."""
        width = sum(v[0].numel() for v in self.w.values())
        self.m = torch.zeros(len(self.lr), width, device=self.dev)
        self.v = torch.zeros_like(self.m)
        self.steps = torch.zeros(len(self.lr), dtype=torch.float64, device=self.dev)

    def state_dict(self, row: int) -> dict[str, torch.Tensor]:
        """Model ``row``'s weights, as its own ``ResidualGRU.state_dict()`` (CPU copies)."""
        return _compact({k: v[row].detach().cpu().clone() for k, v in self.w.items()},
                        self.columns[self.slots[row]], self.n_robot)

    def keep(self, rows: list[int]) -> None:
        """Shrink the stack to ``rows`` (models that stopped leave it)."""
        idx = torch.tensor(rows, device=self.dev)
        self.w = {k: v.index_select(0, idx) for k, v in self.w.items()}
        self.m, self.v = self.m.index_select(0, idx), self.v.index_select(0, idx)
        self.steps = self.steps.index_select(0, idx)
        self.lr = self.lr.index_select(0, idx)
        self.weight_decay = self.weight_decay.index_select(0, idx)
        self.slots = [self.slots[r] for r in rows]
        self.train.keep(rows)
        self.val.keep(rows)

    def step(self, batch: tuple[torch.Tensor, ...], active: torch.Tensor,
             trainable: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        """One Adam step per active model, each with its own clip; returns the losses.

        ``trainable``: per weight, a ``(M,)`` 0/1 mask of the models that update it (the
        others' gradient is zero, so it neither counts in their clip nor moves them).
        Each model's regularization applies: its inputs are perturbed
        (:meth:`_perturb`), and its weights decay before its Adam update (AdamW's order)."""
        batch, h1_keep = self._perturb(batch)
        loss, grads = stacked_gru.loss_and_grads(self.w, *batch, ws=self.ws, h1_keep=h1_keep)
        if trainable is not None:
            for k, g in grads.items():
                g.mul_(trainable[k].to(g.dtype).view((-1,) + (1,) * (g.dim() - 1)))
        m = len(self.slots)
        g = torch.cat([grads[k].reshape(m, -1) for k in self.names], dim=1,
                      out=self.ws.get("flat_grad", tuple(self.m.shape), self.m))
        b1, b2 = BETAS
        a = active.to(self.steps.dtype)
        self.steps += a
        t = self.steps.clamp(min=1)
        af = active.to(g.dtype)
        update = self.ws.get("update", tuple(g.shape), g)
        adam_kernel.clip_adam_step(
            g, self.m, self.v, self.s.grad_clip, CLIP_EPS, b1_weight=(1 - b1) * af, b2=b2,
            b2_keep=1 - (1 - b2) * af, bc2_sqrt=torch.sqrt(1 - b2 ** t).to(g.dtype),
            step_size=((self.lr / (1 - b1 ** t)) * a).to(g.dtype),  # 0: a model sitting out
            eps=EPS, update=update)
        decay = None
        if bool(self.weight_decay.any()):
            decay = (1 - self.lr * self.weight_decay * a).to(g.dtype)[:, None]
        widths = [self.w[k][0].numel() for k in self.names]
        for k, u in zip(self.names, update.split(widths, dim=1), strict=True):
            flat = self.w[k].view(m, -1)
            if decay is not None:
                flat.mul_(decay)
            flat.sub_(u)
        return loss

    def _perturb(self, batch: tuple[torch.Tensor, ...]
                 ) -> tuple[tuple[torch.Tensor, ...], torch.Tensor | None]:
        """The batch with each stochastic model's observed state perturbed, and the
        between-cell dropout multipliers ``(steps, M, H, B)`` (``None`` when no model has
        dropout). Each model draws for its own real rows from its own generator, in its
        own column order, exactly as :func:`train_one` draws for the model alone."""
        rows = [(i, self.slots[i]) for i in range(len(self.slots))
                if self.gens[self.slots[i]] is not None]
        if not rows:
            return batch, None
        robot, state, target, mask = batch
        steps, hid = robot.shape[0] - 1, self.s.hidden
        counts = mask.sum(dim=1).long().tolist()
        h1_keep = None
        if any(self.regs[j].dropout > 0 for _, j in rows):
            h1_keep = torch.ones(steps, len(self.slots), hid, mask.shape[1], device=self.dev)
        for i, j in rows:
            n = counts[i]
            if n == 0:
                continue
            cols = self.column_index[j]
            own = state[:, i, cols, :n].permute(2, 0, 1).cpu()  # (n, obs, n_own)
            d = draw(self.regs[j], self.gens[j], own, steps, hid)
            if d.state is not None:
                state[:, i, cols, :n] = d.state.permute(1, 2, 0).to(self.dev)
            if d.h1_keep is not None:
                h1_keep[:, i, :, :n] = d.h1_keep.permute(1, 2, 0).to(self.dev)
        return (robot, state, target, mask), h1_keep

    def val_loss(self, chunk: int = VAL_CHUNK) -> torch.Tensor:
        """Each model's mean validation loss (its training loss, MSE or NLL of P, over its
        validation windows), in passes of at most ``chunk`` windows per model, padded only
        to the longest set."""
        total = torch.zeros(len(self.slots), dtype=torch.float64, device=self.dev)
        longest = max(self.val.sizes)
        for lo in range(0, longest, chunk):
            rows = [np.arange(lo, min(lo + chunk, n)) for n in self.val.sizes]
            robot, state, target, mask = self.val.batch(rows, min(chunk, longest - lo))
            out, tape = stacked_gru.forward(self.w, robot, state, target.shape[0],
                                            self.ws_val, keep_tape=False)
            if tape.spread is None:
                err = (out[:, :, :3] - target) * mask[:, None, :]
                total += (err * err).sum(dim=(0, 2, 3)).double()
            else:
                per = gaussian_head.nll(out[:, :, :3].movedim(2, -1),
                                        tape.spread.movedim(2, -1), target.movedim(2, -1))
                total += (per * mask).sum(dim=(0, 2)).double()
        n = torch.tensor(self.val.sizes, dtype=torch.float64, device=self.dev)
        per_tick = 1 if self.gaussian else target.shape[2]  # the MSE is a mean over P's 3
        return total / (n * target.shape[0] * per_tick)


class Pool:
    """The windows of every model of a stack, concatenated, gathered into padded batches.

    ``columns``/``width``: each part's state features are placed at its columns of a
    ``width``-column state (zeros elsewhere); by default every part has the same width."""

    def __init__(self, parts: Sequence[ModelData], dev: torch.device,
                 columns: Sequence[tuple[int, ...]] | None = None, width: int | None = None):
        self.sizes = [len(p) for p in parts]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)[:-1]]).astype(np.int64)

        def placed(p: ModelData, cols: tuple[int, ...]) -> np.ndarray:
            if width is None or cols == tuple(range(width)):
                return p.state
            out = np.zeros((*p.state.shape[:-1], width), np.float32)
            out[..., list(cols)] = p.state
            return out

        def cat(arrays: Sequence[np.ndarray]) -> torch.Tensor:
            return torch.from_numpy(np.concatenate(arrays).astype(np.float32)).to(dev)

        cols = columns or [tuple(range(p.state.shape[-1])) for p in parts]
        self.robot, self.target = (cat([getattr(p, k) for p in parts])
                                   for k in ("robot", "target"))
        self.state = cat([placed(p, c) for p, c in zip(parts, cols, strict=True)])
        self.dev = dev

    def keep(self, rows: list[int]) -> None:
        self.sizes = [self.sizes[r] for r in rows]
        self.offsets = self.offsets[rows]

    def batch(self, rows: Sequence[np.ndarray], size: int) -> tuple[torch.Tensor, ...]:
        """``robot, state, target`` of ``rows`` (one index array per model, each at most
        ``size`` long) in the engine's layout ``(steps, M, features, size)``, padded to
        ``size``, and the ``(M, size)`` mask of real rows."""
        m = len(rows)
        idx = np.zeros((m, size), np.int64)
        mask = np.zeros((m, size), np.float32)
        for i, r in enumerate(rows):
            idx[i] = self.offsets[i]
            idx[i, : r.size] = self.offsets[i] + r
            mask[i, : r.size] = 1.0
        flat = torch.from_numpy(idx.reshape(-1)).to(self.dev)

        def take(a: torch.Tensor) -> torch.Tensor:  # (steps, M, features, size)
            return a.index_select(0, flat).view(m, size, *a.shape[1:]).permute(
                2, 0, 3, 1).contiguous()

        return (take(self.robot), take(self.state), take(self.target),
                torch.from_numpy(mask).to(self.dev))


def train_stack(jobs: Sequence[Job], s: Settings, dev: torch.device,
                on_epoch: Callable[[int, int, int], None] | None = None,
                notify: Callable[[str], None] = print,
                start: Sequence[Mapping[str, torch.Tensor]] | None = None) -> list[Trained]:
    """Train every job; returns one :class:`Trained` per job, in order.

    ``on_epoch(epoch, live, last)`` is called after every epoch with the number of models
    still training and the last epoch the stopping rule still allows any of them (their
    best epoch plus the patience, at most the cap), so a progress bar can show what is
    left rather than ``max_epochs``; ``notify`` receives the message of a memory split;
    ``start``: each job's initial ``state_dict`` (default: :func:`initial_weights`).
    """
    size = stack_size(jobs, s, dev)
    if size < len(jobs):
        notify(f"{len(jobs)} models do not fit one stack in the free memory of {dev} "
               f"({free_bytes(dev) / 2**30:.1f} GiB): training them as "
               f"{math.ceil(len(jobs) / size)} consecutive stacks of at most {size}")
    out: list[Trained] = []
    for lo in range(0, len(jobs), size):
        out += _train_one_stack(jobs[lo:lo + size], s, dev, on_epoch,
                                None if start is None else start[lo:lo + size])
    return out


def _train_one_stack(jobs: Sequence[Job], s: Settings, dev: torch.device,
                     on_epoch: Callable[[int, int, int], None] | None,
                     start: Sequence[Mapping[str, torch.Tensor]] | None) -> list[Trained]:
    stack = Stack(jobs, s, dev, start)
    rngs = [np.random.default_rng(j.seed) for j in jobs]
    stops = [_Stopping(s) for _ in jobs]
    done: dict[int, Trained] = {}
    b = s.batch_size
    for epoch in range(s.max_epochs):
        orders = [rngs[j].permutation(len(jobs[j].train)) for j in stack.slots]
        total = torch.zeros(len(orders), dtype=torch.float64, device=dev)
        for i in range(max(math.ceil(o.size / b) for o in orders)):
            rows = [o[i * b:(i + 1) * b] for o in orders]
            counts = torch.tensor([r.size for r in rows], dtype=torch.float64, device=dev)
            total += stack.step(stack.train.batch(rows, b), counts > 0).double() * counts
        sizes = torch.tensor([o.size for o in orders], dtype=torch.float64, device=dev)
        train_loss = (total / sizes).tolist()
        val_loss = stack.val_loss().tolist()
        stay = []
        for row, j in enumerate(stack.slots):
            finished = stops[j].update(epoch, train_loss[row], val_loss[row],
                                       lambda row=row: stack.state_dict(row))
            if finished:
                done[j] = finished
            else:
                stay.append(row)
                stack.lr[row] = stops[j].lr
        if on_epoch:
            last = max((min(stops[stack.slots[row]].best_epoch + s.patience, s.max_epochs - 1)
                        for row in stay), default=epoch)
            on_epoch(epoch, len(stay), last)
        if not stay:
            break
        if len(stay) < len(stack.slots):
            stack.keep(stay)
    return [done[j] for j in range(len(jobs))]


class _Stopping:
    """Best-epoch bookkeeping and the patience rule, shared by the stack and the reference."""

    def __init__(self, s: Settings):
        self.s = s
        self.best_loss, self.best_epoch, self.state = math.inf, -1, None
        self.train_loss: list[float] = []
        self.val_loss: list[float] = []
        self.lr = s.lr
        self.plateau_best, self.bad_epochs = math.inf, 0

    def update(self, epoch: int, train_loss: float, val_loss: float,
               state: Callable[[], dict[str, torch.Tensor]]) -> Trained | None:
        """Record an epoch (and adapt ``lr``); returns the finished model when training
        stops here."""
        self.train_loss.append(train_loss)
        self.val_loss.append(val_loss)
        if val_loss < self.plateau_best:  # ReduceLROnPlateau(threshold=0, cooldown=0)
            self.plateau_best, self.bad_epochs = val_loss, 0
        else:
            self.bad_epochs += 1
        if self.bad_epochs > self.s.lr_patience and self.s.lr_factor != 1.0:
            self.lr *= self.s.lr_factor
            self.bad_epochs = 0
        if val_loss < self.best_loss:
            self.best_loss, self.best_epoch, self.state = val_loss, epoch, state()
        by_patience = epoch - self.best_epoch >= self.s.patience
        if not by_patience and epoch + 1 < self.s.max_epochs:
            return None
        return Trained(self.state, self.best_epoch, self.best_loss, epoch,
                       "patience" if by_patience else "max_epochs", self.train_loss,
                       self.val_loss)


def with_patience(val_loss: Sequence[float], patience: int) -> tuple[float, int]:
    """``(best validation loss, epochs trained)`` of a model trained with ``patience``
    instead, from its validation history under a larger one. Not an estimate: the
    learning-rate schedule reads only the validation losses, so a shorter patience trains
    the same trajectory and only stops sooner (exactly for a model alone; in a stack, to
    the rounding of batched products whose stack shrinks at other epochs)."""
    best, best_epoch = math.inf, -1
    for epoch, v in enumerate(val_loss):
        if v < best:
            best, best_epoch = v, epoch
        if epoch - best_epoch >= patience:
            return best, epoch + 1
    return best, len(val_loss)


def batch_loss(model: ResidualGRU, d: ModelData, idx: np.ndarray | slice, dev: torch.device,
               reg: Regularization | None = None, gen: torch.Generator | None = None
               ) -> torch.Tensor:
    """The loss of windows ``idx`` of ``d``: the paper's mean squared error of the
    predicted normalized P, or with a Gaussian head the mean NLL (the stacked engine's,
    ``stacked_gru``, equals it per model); with ``gen``, the inputs perturbed by ``reg``
    (training)."""
    def tensor(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a[idx], dtype=torch.float32, device=dev)

    robot, state, pred = tensor(d.robot), tensor(d.state), d.target.shape[1]
    h1_keep = None
    if gen is not None:
        drawn = draw(reg, gen, state.cpu(), robot.shape[1] - 1, model.hidden)
        state = state if drawn.state is None else drawn.state.to(dev)
        h1_keep = None if drawn.h1_keep is None else drawn.h1_keep.to(dev)
    out, spread = model.predict(robot, state, pred, h1_keep)
    if spread is not None:
        return torch.mean(gaussian_head.nll(out[..., :3], spread, tensor(d.target)))
    return torch.mean((out[..., :3] - tensor(d.target)) ** 2)


def train_one(job: Job, s: Settings, dev: torch.device) -> Trained:
    """The one-model reference: what every model of a stack must equal, step for step
    (``torch.optim.AdamW``, which is Adam at ``weight_decay`` 0)."""
    first = job.train
    model = initial_weights(first.robot.shape[-1], first.state.shape[-1], s.hidden,
                            job.seed, s.gaussian).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=s.lr, betas=BETAS, eps=EPS,
                            weight_decay=job.reg.weight_decay)
    gen = generator(job.seed) if job.reg.stochastic else None
    plateau = (torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, factor=s.lr_factor, patience=s.lr_patience, threshold=0.0)
        if s.lr_factor != 1.0 else None)
    rng = np.random.default_rng(job.seed)
    stop = _Stopping(s)
    n = len(job.train)
    for epoch in range(s.max_epochs):
        model.train()
        order = rng.permutation(n)
        total = 0.0
        for i in range(0, n, s.batch_size):
            idx = order[i:i + s.batch_size]
            opt.zero_grad()
            loss = batch_loss(model, job.train, idx, dev, job.reg, gen)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), s.grad_clip)
            opt.step()
            total += loss.item() * idx.size
        model.eval()
        with torch.inference_mode():
            val = sum(float(batch_loss(model, job.val,
                                       np.arange(i, min(i + VAL_CHUNK, len(job.val))), dev))
                      * min(VAL_CHUNK, len(job.val) - i)
                      for i in range(0, len(job.val), VAL_CHUNK)) / len(job.val)
        done = stop.update(epoch, total / n, val, lambda: {
            k: v.detach().cpu().clone() for k, v in model.state_dict().items()})
        if done:
            return done
        if plateau is not None:  # torch's own scheduler: the stack's rule is tested on it
            plateau.step(val)
    raise AssertionError("unreachable: the last epoch always finishes")
