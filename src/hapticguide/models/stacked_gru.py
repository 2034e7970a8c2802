"""M residual GRUs evaluated and differentiated as one network (a leading model axis).

The math is exactly :class:`hapticguide.models.gru.ResidualGRU`'s (two ``nn.GRUCell``, a
linear head, the residual, the decoder feeding back its own output), for ``M`` independent
sets of weights at once: every weight tensor carries a leading model axis and every
product is a batched matmul (``torch.baddbmm``), so one call does the work of ``M`` small
models with the per-call overhead of one.

Why a hand-written backward instead of autograd: per step autograd records about thirty
small nodes and saves their inputs; here the forward keeps only what the gradient needs
(gates, candidate, hidden states), the backward walks the 19 steps once, and the weight
gradients are not accumulated step by step but computed at the end, one batched product
over all (step, model) pairs per weight. :func:`loss_and_grads` is tested equal to
autograd on ``ResidualGRU`` model by model (``tests/test_stacked_training.py``).

Layout: weights are a dict keyed like ``ResidualGRU.state_dict()`` (``cell1.weight_ih`` of
shape ``(M, 3H, n_robot + n_state)``, ...). Activations are time-major and feature-major,
``(steps, M, features, B)``: a step's slice is one contiguous block and every gate (r, z,
n: a range of feature rows) is contiguous within each model, so the elementwise gate math
runs on long contiguous runs (on strided slices it measured 2-6x slower). Inputs:
``robot (obs + pred, M, n_robot, B)``, ``state (obs, M, n_state, B)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

#: Parameter names, in ``ResidualGRU.state_dict()`` order.
NAMES = ("cell1.weight_ih", "cell1.weight_hh", "cell1.bias_ih", "cell1.bias_hh",
         "cell2.weight_ih", "cell2.weight_hh", "cell2.bias_ih", "cell2.bias_hh",
         "head.weight", "head.bias")

Weights = dict[str, torch.Tensor]


def _cell(gi: torch.Tensor, gh: torch.Tensor, h: torch.Tensor, out: torch.Tensor,
          rz: torch.Tensor, n: torch.Tensor) -> None:
    """One GRU cell (PyTorch's gate order r, z, n) on ``(M, features, B)`` blocks; writes
    ``h'`` to ``out``, and the gates the backward needs to ``rz`` and ``n``."""
    hid = h.shape[1]
    torch.add(gi[:, : 2 * hid], gh[:, : 2 * hid], out=rz)
    rz.sigmoid_()
    torch.addcmul(gi[:, 2 * hid:], rz[:, :hid], gh[:, 2 * hid:], out=n)
    n.tanh_()
    torch.lerp(n, h, rz[:, hid:], out=out)  # (1 - z) n + z h


def _cell_backward(dh: torch.Tensor, h_prev: torch.Tensor, rz: torch.Tensor, n: torch.Tensor,
                   ghn: torch.Tensor, dgi: torch.Tensor, dgh: torch.Tensor) -> torch.Tensor:
    """Gradients of one cell step: fills ``dgi``/``dgh`` (pre-activation gradients of the
    input and hidden projections) and returns ``dh * z``, the direct path to ``h_prev``."""
    hid = h_prev.shape[1]
    r, z = rz[:, :hid], rz[:, hid:]
    dn = torch.addcmul(dh, dh, z, value=-1.0)  # dh (1 - z)
    torch.mul(dh, h_prev - n, out=dgi[:, hid: 2 * hid])  # dz
    dnp = dgi[:, 2 * hid:]
    torch.addcmul(dn, dn * n, n, value=-1.0, out=dnp)  # dn (1 - n^2)
    torch.mul(dnp, r, out=dgh[:, 2 * hid:])
    torch.mul(dnp, ghn, out=dgi[:, :hid])  # dr
    drz = dgi[:, : 2 * hid]
    drz.mul_(torch.addcmul(rz, rz, rz, value=-1.0))  # sigmoid' = s (1 - s)
    dgh[:, : 2 * hid].copy_(drz)
    return dh * z


@dataclass
class Tape:
    """What :func:`forward` keeps for :func:`backward`; ``[t]`` is step ``t``."""

    x: torch.Tensor  # (T, M, n_robot + n_state, B): cell 1's input of each step
    h1: torch.Tensor  # (T + 1, M, H, B): h1[0] = 0, h1[t + 1] after step t
    h2: torch.Tensor
    rz1: torch.Tensor  # (T, M, 2H, B): reset and update gates
    n1: torch.Tensor  # (T, M, H, B): candidate
    gh1: torch.Tensor  # (T, M, 3H, B): hidden projection (its candidate part is needed)
    rz2: torch.Tensor
    n2: torch.Tensor
    gh2: torch.Tensor
    obs: int


def _bias(w: torch.Tensor, b: int) -> torch.Tensor:
    """``(M, out)`` -> contiguous ``(M, out, B)``: ``baddbmm`` copies its first operand,
    which is fast from a contiguous block and slow from a broadcast view."""
    return w.unsqueeze(-1).expand(-1, -1, b).contiguous()


def forward(w: Weights, robot: torch.Tensor, state: torch.Tensor,
            pred: int) -> tuple[torch.Tensor, Tape]:
    """Predicted states ``(pred, M, n_state, B)`` of ticks ``obs .. obs + pred - 1``.

    Same semantics as :meth:`ResidualGRU.forward` for each model. Inputs:
    ``robot (steps, M, n_robot, B)`` with at least ``obs + pred - 1`` ticks (the last tick
    of a window is never an input) and ``state (obs, M, n_state, B)``.
    """
    obs, m, n_state, b = state.shape
    n_robot = robot.shape[2]
    hid = w["cell1.weight_hh"].shape[-1]
    steps = obs + pred - 1
    opts = {"device": state.device, "dtype": state.dtype}
    w1i = w["cell1.weight_ih"]
    w1i_s = w1i[:, :, n_robot:].contiguous()  # (M, 3H, n_state): the state columns
    x = torch.empty(steps, m, n_robot + n_state, b, **opts)
    x[:, :, :n_robot] = robot[:steps]
    x[:obs, :, n_robot:] = state
    # input projections of every step's robot data and every observed state, at once
    gi1 = torch.matmul(w1i[:, :, :n_robot], x[:, :, :n_robot])
    gi1 += w["cell1.bias_ih"].unsqueeze(-1)
    gi1[:obs] += torch.matmul(w1i_s, state)
    b1h, b2i, b2h, bo = (_bias(w[k], b) for k in ("cell1.bias_hh", "cell2.bias_ih",
                                                  "cell2.bias_hh", "head.bias"))
    h1 = torch.zeros(steps + 1, m, hid, b, **opts)
    h2 = torch.zeros_like(h1)
    tape = {k: torch.empty(steps, m, width * hid, b, **opts)
            for k, width in (("rz1", 2), ("n1", 1), ("gh1", 3), ("rz2", 2), ("n2", 1),
                             ("gh2", 3))}
    out = torch.empty(pred, m, n_state, b, **opts)
    for t in range(steps):
        if t >= obs:
            gi1[t].baddbmm_(w1i_s, x[t, :, n_robot:])
        gh = torch.baddbmm(b1h, w["cell1.weight_hh"], h1[t], out=tape["gh1"][t])
        _cell(gi1[t], gh, h1[t], h1[t + 1], tape["rz1"][t], tape["n1"][t])
        gi = torch.baddbmm(b2i, w["cell2.weight_ih"], h1[t + 1])
        gh = torch.baddbmm(b2h, w["cell2.weight_hh"], h2[t], out=tape["gh2"][t])
        _cell(gi, gh, h2[t], h2[t + 1], tape["rz2"][t], tape["n2"][t])
        if t >= obs - 1:  # earlier outputs are never used: observed data replace them
            y = out[t - obs + 1]
            torch.baddbmm(bo, w["head.weight"], h2[t + 1], out=y)
            y += x[t, :, n_robot:]
            if t + 1 < steps:
                x[t + 1, :, n_robot:] = y
    return out, Tape(x, h1, h2, obs=obs, **tape)


def backward(w: Weights, tape: Tape, dout: torch.Tensor) -> Weights:
    """Gradients of every weight given ``dout = dL/d(output)``, ``(pred, M, n_state, B)``."""
    steps, m, n_in, b = tape.x.shape
    obs, pred, n_state = tape.obs, dout.shape[0], dout.shape[2]
    n_robot = n_in - n_state
    hid = tape.h1.shape[2]
    opts = {"device": dout.device, "dtype": dout.dtype}
    dgi1 = torch.empty(steps, m, 3 * hid, b, **opts)
    dgh1, dgi2, dgh2 = (torch.empty_like(dgi1) for _ in range(3))
    dys = torch.empty(pred, m, n_state, b, **opts)  # total gradient of each output
    dh1 = torch.zeros(m, hid, b, **opts)
    dh2 = torch.zeros_like(dh1)
    dy = torch.zeros(m, n_state, b, **opts)
    # transposed weights, contiguous: the backward products are W^T @ gradient
    wt = {k: w[k].transpose(1, 2).contiguous() for k in (
        "cell1.weight_hh", "cell2.weight_ih", "cell2.weight_hh", "head.weight")}
    w1i_st = w["cell1.weight_ih"][:, :, n_robot:].transpose(1, 2).contiguous()
    for t in range(steps - 1, -1, -1):
        if t >= obs - 1:
            dy = torch.add(dy, dout[t - obs + 1], out=dys[t - obs + 1])
            dh2 = torch.baddbmm(dh2, wt["head.weight"], dy)
        carry = _cell_backward(dh2, tape.h2[t], tape.rz2[t], tape.n2[t],
                               tape.gh2[t][:, 2 * hid:], dgi2[t], dgh2[t])
        dh2 = torch.baddbmm(carry, wt["cell2.weight_hh"], dgh2[t])
        dh1 = torch.baddbmm(dh1, wt["cell2.weight_ih"], dgi2[t])
        carry = _cell_backward(dh1, tape.h1[t], tape.rz1[t], tape.n1[t],
                               tape.gh1[t][:, 2 * hid:], dgi1[t], dgh1[t])
        dh1 = torch.baddbmm(carry, wt["cell1.weight_hh"], dgh1[t])
        if t >= obs:  # s_t was y_{t-1}: through the residual and through cell 1's input
            dy = torch.baddbmm(dy, w1i_st, dgi1[t])

    def wgrad(dg: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """sum over steps of dg_t x_t^T, per model: one batched product over (t, model)."""
        return torch.matmul(dg, x.transpose(-1, -2)).sum(dim=0)

    def bgrad(dg: torch.Tensor) -> torch.Tensor:
        return dg.sum(dim=0).sum(dim=-1)  # leading dim first: contiguous reductions

    return {
        "cell1.weight_ih": wgrad(dgi1, tape.x),
        "cell1.weight_hh": wgrad(dgh1, tape.h1[:steps]),
        "cell1.bias_ih": bgrad(dgi1),
        "cell1.bias_hh": bgrad(dgh1),
        "cell2.weight_ih": wgrad(dgi2, tape.h1[1:]),
        "cell2.weight_hh": wgrad(dgh2, tape.h2[:steps]),
        "cell2.bias_ih": bgrad(dgi2),
        "cell2.bias_hh": bgrad(dgh2),
        "head.weight": wgrad(dys, tape.h2[obs:]),
        "head.bias": bgrad(dys),
    }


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


def loss_and_grads(w: Weights, robot: torch.Tensor, state: torch.Tensor, target: torch.Tensor,
                   mask: torch.Tensor) -> tuple[torch.Tensor, Weights]:
    """Per-model training loss ``(M,)`` and the gradient of each model's own loss."""
    out, tape = forward(w, robot, state, target.shape[0])
    loss, dout = mse_grad(out, target, mask)
    return loss, backward(w, tape, dout)
