"""M residual GRUs evaluated and differentiated as one network (a leading model axis).

The math is exactly :class:`hapticguide.models.gru.ResidualGRU`'s (two ``nn.GRUCell``, a
linear head, the residual, the decoder feeding back its own output), for ``M`` independent
sets of weights at once: every weight tensor carries a leading model axis and every
product is a batched matmul, so one call does the work of ``M`` small models with the
per-call overhead of one.

Why a hand-written backward instead of autograd: per step autograd records about thirty
small nodes and saves their inputs; here the forward keeps only what the gradient needs
(gates, candidate, hidden states), the backward walks the 19 steps once, and the weight
gradients are not accumulated step by step but computed at the end, one matmul per model
and weight over every (step, window) pair. On the CPU the gate math of a cell step is one
compiled loop (:mod:`hapticguide.models.gru_gates`); on CUDA it is PyTorch operators.
:func:`loss_and_grads` is tested equal to autograd on ``ResidualGRU`` model by model
(``tests/test_stacked_training.py``).

Layout: weights are a dict keyed like ``ResidualGRU.state_dict()`` (``cell1.weight_ih`` of
shape ``(M, 3H, n_robot + n_state)``, ...). Activations are time-major and feature-major,
``(steps, M, features, B)``: a step's slice is one contiguous block, which the gate kernels
stream through (on a model-major layout, where a step is a strided slice, they measured
2.5x slower). For the weight gradients the sequences are transposed once to
``(M, features, steps * B)``, so each is one product of inner size ``steps * B`` per model
(as ``steps`` products of inner size ``B`` it measured 2-3x slower). Inputs:
``robot (obs + pred, M, n_robot, B)``, ``state (obs, M, n_state, B)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from hapticguide.models import gaussian_head, gru_gates

#: Parameter names, in ``ResidualGRU.state_dict()`` order.
NAMES = ("cell1.weight_ih", "cell1.weight_hh", "cell1.bias_ih", "cell1.bias_hh",
         "cell2.weight_ih", "cell2.weight_hh", "cell2.bias_ih", "cell2.bias_hh",
         "head.weight", "head.bias")
#: the Gaussian head's (:mod:`hapticguide.models.gaussian_head`), after the others
SPREAD_NAMES = ("spread.weight", "spread.bias")

Weights = dict[str, torch.Tensor]


def names(w: Weights | dict) -> tuple[str, ...]:
    """The parameter names of weights ``w``, in ``state_dict`` order: with the Gaussian
    head's when ``w`` has them."""
    return NAMES + SPREAD_NAMES if SPREAD_NAMES[0] in w else NAMES


def gate_kernels(dev: torch.device) -> tuple[Callable, Callable, Callable]:
    """``(view, cell_forward, cell_backward)`` of a device.

    On the CPU: the compiled loops of :mod:`hapticguide.models.gru_gates`, which take numpy
    views (``view``) of the buffers; made once per pass, since a ``Tensor.numpy()`` per
    argument and call measured 1.7 of a 20 ms training step. On CUDA: the same math as
    PyTorch operators (:func:`_cell_torch`, :func:`_cell_backward_torch`) on the tensors."""
    if dev.type == "cpu":
        gru_gates.use_torch_threads()
        return torch.Tensor.numpy, gru_gates.cell_forward, gru_gates.cell_backward
    return (lambda a: a), _cell_torch, _cell_backward_torch


def _cell_torch(gi: torch.Tensor, bi: torch.Tensor, gh: torch.Tensor, bh: torch.Tensor,
                h: torch.Tensor, out: torch.Tensor, rz: torch.Tensor, n: torch.Tensor,
                ghn: torch.Tensor) -> None:
    """One cell step on ``(M, features, B)`` blocks: writes ``h'`` to ``out`` and the tape,
    as :func:`hapticguide.models.gru_gates.cell_forward` does on the CPU (CUDA)."""
    hid = h.shape[1]
    gi = gi + bi.unsqueeze(-1)
    torch.add(gh[:, 2 * hid:], bh[:, 2 * hid:].unsqueeze(-1), out=ghn)
    torch.add(gi[:, : 2 * hid], gh[:, : 2 * hid], out=rz)
    rz.add_(bh[:, : 2 * hid].unsqueeze(-1)).sigmoid_()
    torch.addcmul(gi[:, 2 * hid:], rz[:, :hid], ghn, out=n)
    n.tanh_()
    torch.lerp(n, h, rz[:, hid:], out=out)  # (1 - z) n + z h


def _cell_backward_torch(dh: torch.Tensor, h: torch.Tensor, rz: torch.Tensor, n: torch.Tensor,
                         ghn: torch.Tensor, dgi: torch.Tensor, dgh: torch.Tensor, t: int,
                         carry: torch.Tensor) -> None:
    """Gradients of cell step ``t``, as :func:`hapticguide.models.gru_gates.cell_backward`
    computes them on the CPU (CUDA): fills ``dgi[:, :, t]``/``dgh[:, :, t]`` (model-major
    ``(M, 3H, T, B)``) and writes ``dh * z`` to ``carry``."""
    dgi, dgh = dgi[:, :, t], dgh[:, :, t]
    hid = h.shape[1]
    r, z = rz[:, :hid], rz[:, hid:]
    dnp = dh * (1 - z) * (1 - n * n)  # through tanh
    torch.mul(dh * (h - n), z * (1 - z), out=dgi[:, hid: 2 * hid])  # dz
    dgi[:, 2 * hid:] = dnp
    torch.mul(dnp * ghn, r * (1 - r), out=dgi[:, :hid])  # dr
    dgh[:, : 2 * hid] = dgi[:, : 2 * hid]
    torch.mul(dnp, r, out=dgh[:, 2 * hid:])
    torch.mul(dh, z, out=carry)


class Workspace:
    """Buffers kept from one call to the next: a training step's sequences are tens of MB,
    and fresh allocations of that size come from the OS, page-faulted on first touch,
    which measured a third of a step. What :func:`forward` and :func:`backward` return
    lives in these buffers until the next call with the same workspace."""

    def __init__(self) -> None:
        self._buffers: dict[str, torch.Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """An uninitialised ``shape`` buffer of ``like``'s dtype and device."""
        t = self._buffers.get(name)
        if t is None or t.shape != shape or t.dtype != like.dtype or t.device != like.device:
            t = self._buffers[name] = torch.empty(shape, dtype=like.dtype, device=like.device)
        return t


@dataclass
class Tape:
    """What :func:`forward` keeps for :func:`backward`; ``[t]`` is step ``t``."""

    x: torch.Tensor  # (T, M, n_robot + n_state, B): cell 1's input of each step
    h1: torch.Tensor  # (T + 1, M, H, B): h1[0] = 0, h1[t + 1] after step t
    h2: torch.Tensor
    rz1: torch.Tensor  # (T, M, 2H, B): reset and update gates
    n1: torch.Tensor  # (T, M, H, B): candidate
    ghn1: torch.Tensor  # (T, M, H, B): the candidate's hidden term W_hn h + b_hn
    rz2: torch.Tensor
    n2: torch.Tensor
    ghn2: torch.Tensor
    obs: int
    #: between-cell dropout: ``(T, M, H, B)`` multipliers of h1 as cell 2's input, and
    #: cell 2's inputs so dropped; ``None`` without dropout
    h1_keep: torch.Tensor | None = None
    h1_in2: torch.Tensor | None = None
    #: the Gaussian head's outputs ``(pred, M, 4, B)``; ``None`` without the head
    spread: torch.Tensor | None = None


def forward(w: Weights, robot: torch.Tensor, state: torch.Tensor, pred: int,
            ws: Workspace | None = None, keep_tape: bool = True,
            h1_keep: torch.Tensor | None = None) -> tuple[torch.Tensor, Tape]:
    """Predicted states ``(pred, M, n_state, B)`` of ticks ``obs .. obs + pred - 1``.

    Same semantics as :meth:`ResidualGRU.forward` for each model. Inputs:
    ``robot (steps, M, n_robot, B)`` with at least ``obs + pred - 1`` ticks (the last tick
    of a window is never an input) and ``state (obs, M, n_state, B)``. Without
    ``keep_tape`` (evaluation) the gates and hidden states of a step overwrite the
    previous step's, and the returned tape cannot be differentiated. ``h1_keep``
    ``(obs + pred - 1, M, H, B)``: dropout multipliers of cell 1's output as cell 2's
    input (training with dropout; :mod:`hapticguide.models.regularization`).
    """
    view, cell, _ = gate_kernels(state.device)
    obs, m, n_state, b = state.shape
    n_robot = robot.shape[2]
    hid = w["cell1.weight_hh"].shape[-1]
    steps = obs + pred - 1
    w1i = w["cell1.weight_ih"]
    w1i_s = w1i[:, :, n_robot:].contiguous()  # (M, 3H, n_state): the state columns
    ws = ws or Workspace()
    x = ws.get("x", (steps, m, n_robot + n_state, b), state)
    x[:, :, :n_robot] = robot[:steps]
    x[:obs, :, n_robot:] = state
    # input projections of every step's robot data and every observed state, at once
    gi1 = torch.matmul(w1i[:, :, :n_robot], x[:, :, :n_robot],
                       out=ws.get("gi1", (steps, m, 3 * hid, b), state))
    gi1[:obs] += torch.matmul(w1i_s, state)
    b1i, b1h, b2i, b2h = (w[k] for k in ("cell1.bias_ih", "cell1.bias_hh", "cell2.bias_ih",
                                         "cell2.bias_hh"))
    bo = w["head.bias"].unsqueeze(-1).expand(-1, -1, b).contiguous()
    kept = steps if keep_tape else 1  # without the tape: one step's gates, two h rows
    h1, h2 = (ws.get(k, (steps + 1 if keep_tape else 2, m, hid, b), state) for k in ("h1", "h2"))
    h1[0], h2[0] = 0.0, 0.0
    tape = {k: ws.get(k, (kept, m, width * hid, b), state)
            for k, width in (("rz1", 2), ("n1", 1), ("ghn1", 1), ("rz2", 2), ("n2", 1),
                             ("ghn2", 1))}
    gi2, gh = ws.get("gi2", (m, 3 * hid, b), state), ws.get("gh", (m, 3 * hid, b), state)
    out = ws.get("out", (pred, m, n_state, b), state)
    spread = None
    if SPREAD_NAMES[0] in w:
        spread = ws.get("spread", (pred, m, w["spread.bias"].shape[-1], b), state)
        bs = w["spread.bias"].unsqueeze(-1).expand(-1, -1, b).contiguous()
    h1_in2 = None if h1_keep is None else ws.get("h1_in2", (steps, m, hid, b), state)
    # the gate kernels' views of the buffers (numpy on the CPU), step-indexed in the loop
    gi1_k, gi2_k, gh_k, h1_k, h2_k, b1i_k, b1h_k, b2i_k, b2h_k = (
        view(a) for a in (gi1, gi2, gh, h1, h2, b1i, b1h, b2i, b2h))
    rz1, n1, ghn1, rz2, n2, ghn2 = (view(tape[k]) for k in ("rz1", "n1", "ghn1", "rz2",
                                                              "n2", "ghn2"))
    for t in range(steps):
        if t >= obs:  # the state input is the previous step's prediction
            gi1[t].baddbmm_(w1i_s, x[t, :, n_robot:])
        g, h, h_next = (t, t, t + 1) if keep_tape else (0, t % 2, (t + 1) % 2)
        torch.bmm(w["cell1.weight_hh"], h1[h], out=gh)
        cell(gi1_k[t], b1i_k, gh_k, b1h_k, h1_k[h], h1_k[h_next], rz1[g], n1[g], ghn1[g])
        into2 = h1[h_next] if h1_in2 is None else torch.mul(h1[h_next], h1_keep[t],
                                                            out=h1_in2[t])
        torch.bmm(w["cell2.weight_ih"], into2, out=gi2)
        torch.bmm(w["cell2.weight_hh"], h2[h], out=gh)
        cell(gi2_k, b2i_k, gh_k, b2h_k, h2_k[h], h2_k[h_next], rz2[g], n2[g], ghn2[g])
        if t >= obs - 1:  # earlier outputs are never used: observed data replace them
            y = out[t - obs + 1]
            torch.baddbmm(bo, w["head.weight"], h2[h_next], out=y)
            y += x[t, :, n_robot:]
            if spread is not None:
                torch.baddbmm(bs, w["spread.weight"], h2[h_next], out=spread[t - obs + 1])
            if t + 1 < steps:
                x[t + 1, :, n_robot:] = y
    return out, Tape(x, h1, h2, obs=obs, h1_keep=h1_keep, h1_in2=h1_in2, spread=spread,
                     **tape)


def backward(w: Weights, tape: Tape, dout: torch.Tensor, ws: Workspace | None = None,
             dspread: torch.Tensor | None = None) -> Weights:
    """Gradients of every weight given ``dout = dL/d(output)``, ``(pred, M, n_state, B)``,
    and for the Gaussian head ``dspread = dL/d(spread)``, ``(pred, M, 4, B)``."""
    steps, m, n_in, b = tape.x.shape
    obs, pred, n_state = tape.obs, dout.shape[0], dout.shape[2]
    n_robot = n_in - n_state
    hid = tape.h1.shape[2]
    if tape.h1.shape[0] != steps + 1:
        raise ValueError("backward needs a tape kept by forward(..., keep_tape=True)")
    view, _, cell_backward = gate_kernels(dout.device)
    ws = ws or Workspace()
    dgi1, dgh1, dgi2, dgh2 = (ws.get(k, (m, 3 * hid, steps, b), dout)  # model-major
                              for k in ("dgi1", "dgh1", "dgi2", "dgh2"))
    dys = ws.get("dys", (pred, m, n_state, b), dout)  # total gradient of each output
    dh1, dh2, carry, dh1_in2 = (ws.get(k, (m, hid, b), dout)
                                for k in ("dh1", "dh2", "carry", "dh1_in2"))
    dh1.zero_()
    dh2.zero_()
    dy = torch.zeros(m, n_state, b, device=dout.device, dtype=dout.dtype)
    # transposed weights, contiguous: the backward products are W^T @ gradient
    wt = {k: w[k].transpose(1, 2).contiguous() for k in (
        "cell1.weight_hh", "cell2.weight_ih", "cell2.weight_hh", "head.weight",
        *SPREAD_NAMES[:1 if dspread is not None else 0])}
    w1i_st = w["cell1.weight_ih"][:, :, n_robot:].transpose(1, 2).contiguous()
    # the gate kernels' views (numpy on the CPU)
    dh1_k, dh2_k, carry_k, dgi1_k, dgh1_k, dgi2_k, dgh2_k = (
        view(a) for a in (dh1, dh2, carry, dgi1, dgh1, dgi2, dgh2))
    tape_k = {k: view(getattr(tape, k)) for k in (
        "h1", "rz1", "n1", "ghn1", "h2", "rz2", "n2", "ghn2")}
    for t in range(steps - 1, -1, -1):
        if t >= obs - 1:
            dy = torch.add(dy, dout[t - obs + 1], out=dys[t - obs + 1])
            dh2.baddbmm_(wt["head.weight"], dy)
            if dspread is not None:
                dh2.baddbmm_(wt["spread.weight"], dspread[t - obs + 1])
        cell_backward(dh2_k, *(tape_k[k][t] for k in ("h2", "rz2", "n2", "ghn2")), dgi2_k,
                      dgh2_k, t, carry_k)
        torch.baddbmm(carry, wt["cell2.weight_hh"], dgh2[:, :, t], out=dh2)
        if tape.h1_keep is None:
            dh1.baddbmm_(wt["cell2.weight_ih"], dgi2[:, :, t])
        else:  # through the dropout: only the kept units, scaled
            dh1.addcmul_(torch.bmm(wt["cell2.weight_ih"], dgi2[:, :, t], out=dh1_in2),
                         tape.h1_keep[t])
        cell_backward(dh1_k, *(tape_k[k][t] for k in ("h1", "rz1", "n1", "ghn1")), dgi1_k,
                      dgh1_k, t, carry_k)
        torch.baddbmm(carry, wt["cell1.weight_hh"], dgh1[:, :, t], out=dh1)
        if t >= obs:  # s_t was y_{t-1}: through the residual and through cell 1's input
            dy = torch.baddbmm(dy, w1i_st, dgi1[:, :, t])

    def model_major(name: str, a: torch.Tensor) -> torch.Tensor:
        """``(T, M, F, B)`` -> ``(M, F, T * B)``: every step and window of a model and
        feature in one run, the layout of the weight-gradient products."""
        t, _, f, _ = a.shape
        out = ws.get(name, (m, f, t, b), a)
        out.copy_(a.permute(1, 2, 0, 3))
        return out.view(m, f, t * b)

    h1, h2 = model_major("h1_t", tape.h1), model_major("h2_t", tape.h2)  # (M, H, (T+1) B)
    into2 = h1[:, :, b:] if tape.h1_in2 is None else model_major("h1_in2_t", tape.h1_in2)
    grads: Weights = {}
    for layer, dgi, dgh, inputs, hidden in ((1, dgi1, dgh1, model_major("x_t", tape.x), h1),
                                            (2, dgi2, dgh2, into2, h2)):
        for part, dg, a in (("ih", dgi, inputs), ("hh", dgh, hidden[:, :, : steps * b])):
            dg = dg.view(m, 3 * hid, steps * b)
            grads[f"cell{layer}.weight_{part}"] = torch.bmm(dg, a.transpose(1, 2))
            grads[f"cell{layer}.bias_{part}"] = dg.sum(dim=-1)
    dys = model_major("dys_t", dys)
    grads["head.weight"] = torch.bmm(dys, h2[:, :, obs * b:].transpose(1, 2))
    grads["head.bias"] = dys.sum(dim=-1)
    if dspread is not None:
        ds = model_major("dspread_t", dspread)
        grads["spread.weight"] = torch.bmm(ds, h2[:, :, obs * b:].transpose(1, 2))
        grads["spread.bias"] = ds.sum(dim=-1)
    return {k: grads[k] for k in names(w)}


def mse_grad(out: torch.Tensor, target: torch.Tensor,
             mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-model loss and its gradient: the paper's MSE of P (the first 3 state rows).

    ``target (pred, M, 3, B)``; ``mask (M, B)`` marks real rows (a model's last batch of an
    epoch is padded to the stack's batch size). Each model's loss is the mean over its own
    real rows, exactly ``ResidualGRU``'s ``mean((pred[..., :3] - target) ** 2)``.
    """
    count = mask.sum(dim=1).clamp(min=1) * (target.shape[0] * target.shape[2])
    err = (out[:, :, :3] - target) * mask[:, None, :]
    loss = (err * err).sum(dim=(0, 2, 3)) / count
    dout = torch.zeros_like(out)
    dout[:, :, :3] = err * (2.0 / count)[:, None, None]
    return loss, dout


def nll_grad(out: torch.Tensor, spread: torch.Tensor, target: torch.Tensor,
             mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-model loss and its gradients for the Gaussian head: the mean over a model's real
    rows and ticks of :func:`hapticguide.models.gaussian_head.nll`. Returns ``(loss (M,),
    dL/d(out), dL/d(spread))``; the elementwise gradient comes from autograd on this small
    function (the recurrent part stays hand-written)."""
    count = mask.sum(dim=1).clamp(min=1) * target.shape[0]
    with torch.enable_grad():
        mean = out[:, :, :3].detach().requires_grad_(True)
        s = spread.detach().requires_grad_(True)
        per = gaussian_head.nll(mean.movedim(2, -1), s.movedim(2, -1),
                                target.movedim(2, -1))  # (pred, M, B)
        loss = (per * mask).sum(dim=(0, 2)) / count
        d_mean, d_spread = torch.autograd.grad(loss.sum(), (mean, s))
    dout = torch.zeros_like(out)
    dout[:, :, :3] = d_mean
    return loss.detach(), dout, d_spread


def loss_and_grads(w: Weights, robot: torch.Tensor, state: torch.Tensor, target: torch.Tensor,
                   mask: torch.Tensor, ws: Workspace | None = None,
                   h1_keep: torch.Tensor | None = None) -> tuple[torch.Tensor, Weights]:
    """Per-model training loss ``(M,)`` and the gradient of each model's own loss
    (``h1_keep``: between-cell dropout, as in :func:`forward`): the paper's MSE, or the
    NLL when ``w`` has the Gaussian head."""
    ws = ws or Workspace()
    out, tape = forward(w, robot, state, target.shape[0], ws, h1_keep=h1_keep)
    if tape.spread is None:
        loss, dout = mse_grad(out, target, mask)
        return loss, backward(w, tape, dout, ws)
    loss, dout, dspread = nll_grad(out, tape.spread, target, mask)
    return loss, backward(w, tape, dout, ws, dspread)
