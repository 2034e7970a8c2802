"""Compiled single-window inference of :class:`~hapticguide.models.gru.ResidualGRU`.

Why this exists: on one window (batch 1, hidden 64) the model does about 0.8 M multiply-adds
over 19 recurrent steps, microseconds of arithmetic, but eager PyTorch spends over 1 ms on
per-operator dispatch (TorchScript about 0.6 ms, ONNX Runtime about 0.5 ms on this CPU;
``bench/results/train.json``). A robot asks for one prediction per 250 ms tick, so the
serving path (:class:`hapticguide.serving.predictor.Predictor`) runs the same equations as one
numba-compiled loop nest: no dispatch, everything in L1 cache.

The kernel is the forward pass of ``ResidualGRU.forward`` for a single window, written out
(paper eqs. (3)-(7), PyTorch's GRU gate order r, z, n). Training and the stored predictions
still use the PyTorch model; tests check that both agree to float32 rounding
(``fastmath`` lets the compiler reorder sums, so results differ in the last bits, but are
deterministic on one machine). The first call compiles (a few seconds); the machine code is
cached beside this file (``__pycache__``) for later processes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from hapticguide.models.gru import ResidualGRU


@numba.njit(cache=True, fastmath=True)
def _gru_cell(x: np.ndarray, h: np.ndarray, w_ih: np.ndarray, w_hh: np.ndarray,
              b_ih: np.ndarray, b_hh: np.ndarray, out: np.ndarray, gi: np.ndarray,
              gh: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out = GRUCell(x, h)`` with PyTorch's weight layout ``(3 * hidden, in)``."""
    hid = h.shape[0]
    for j in range(3 * hid):
        a = b_ih[j]
        for k in range(x.shape[0]):
            a += w_ih[j, k] * x[k]
        gi[j] = a
        c = b_hh[j]
        for k in range(hid):
            c += w_hh[j, k] * h[k]
        gh[j] = c
    for j in range(hid):
        r = 1.0 / (1.0 + np.exp(-(gi[j] + gh[j])))
        z = 1.0 / (1.0 + np.exp(-(gi[hid + j] + gh[hid + j])))
        n = np.tanh(gi[2 * hid + j] + r * gh[2 * hid + j])
        out[j] = (1.0 - z) * n + z * h[j]


@numba.njit(cache=True, fastmath=True)
def _forward(robot: np.ndarray, state_obs: np.ndarray, pred: int, w1i: np.ndarray,
             w1h: np.ndarray, b1i: np.ndarray, b1h: np.ndarray, w2i: np.ndarray,
             w2h: np.ndarray, b2i: np.ndarray, b2h: np.ndarray, wo: np.ndarray,
             bo: np.ndarray, ws: np.ndarray, bs: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    obs, n_robot, n_state = state_obs.shape[0], robot.shape[1], state_obs.shape[1]
    hid = w1h.shape[1]
    h1 = np.zeros(hid, np.float32)
    h2 = np.zeros(hid, np.float32)
    tmp = np.empty(hid, np.float32)
    gi = np.empty(3 * hid, np.float32)
    gh = np.empty(3 * hid, np.float32)
    x = np.empty(n_robot + n_state, np.float32)
    s = np.empty(n_state, np.float32)
    y = state_obs[0].copy()
    out = np.empty((pred, n_state), np.float32)
    spread = np.empty((pred, ws.shape[0]), np.float32)  # (pred, 0) without the head
    for t in range(obs + pred - 1):
        s[:] = state_obs[t] if t < obs else y  # observed data, then own predictions
        x[:n_robot] = robot[t]
        x[n_robot:] = s
        _gru_cell(x, h1, w1i, w1h, b1i, b1h, tmp, gi, gh)
        h1[:] = tmp
        _gru_cell(h1, h2, w2i, w2h, b2i, b2h, tmp, gi, gh)
        h2[:] = tmp
        for j in range(n_state):
            a = bo[j]
            for k in range(hid):
                a += wo[j, k] * h2[k]
            y[j] = a + s[j]  # residual: the network models the change
        if t >= obs - 1:
            out[t - obs + 1] = y
            for j in range(ws.shape[0]):  # the Gaussian head reads the same h2
                a = bs[j]
                for k in range(hid):
                    a += ws[j, k] * h2[k]
                spread[t - obs + 1, j] = a
    return out, spread


@dataclass(frozen=True)
class GRUKernel:
    """Float32 copies of a :class:`ResidualGRU`'s weights and the compiled forward pass."""

    n_robot: int
    n_state: int
    #: cell1 ih, hh, b_ih, b_hh; cell2 ...; head W, b; the Gaussian head's W, b (``(0,
    #: hidden)`` and ``(0,)`` for a point model)
    weights: tuple[np.ndarray, ...]

    @property
    def gaussian(self) -> bool:
        return self.weights[-1].shape[0] > 0

    @classmethod
    def from_model(cls, model: ResidualGRU) -> GRUKernel:
        tensors = []
        for cell in (model.cell1, model.cell2):
            tensors += [cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh]
        tensors += [model.head.weight, model.head.bias]
        if model.spread is not None:
            tensors += [model.spread.weight, model.spread.bias]
        weights = [np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32)
                   for t in tensors]
        if model.spread is None:
            weights += [np.zeros((0, model.hidden), np.float32), np.zeros(0, np.float32)]
        return cls(model.n_robot, model.n_state, tuple(weights))

    def __call__(self, robot: np.ndarray, state_obs: np.ndarray, pred: int) -> np.ndarray:
        """``ResidualGRU.forward`` of one window, without the batch axis.

        ``robot``: ``(obs + pred, n_robot)`` normalized R (the last tick unused);
        ``state_obs``: ``(obs, n_state)``. Returns ``(pred, n_state)`` float32.
        """
        return self.predict(robot, state_obs, pred)[0]

    def predict(self, robot: np.ndarray, state_obs: np.ndarray,
                pred: int) -> tuple[np.ndarray, np.ndarray | None]:
        """``ResidualGRU.predict`` of one window: the states of :meth:`__call__` and, for a
        Gaussian-head model, the head's raw outputs ``(pred, 4)`` (else ``None``)."""
        obs = state_obs.shape[0]
        if robot.shape != (obs + pred, self.n_robot) or state_obs.shape[1] != self.n_state:
            raise ValueError(f"kernel expects robot ({obs + pred}, {self.n_robot}) and state "
                             f"({obs}, {self.n_state}); got {robot.shape}, {state_obs.shape}")
        out, spread = _forward(np.ascontiguousarray(robot, dtype=np.float32),
                               np.ascontiguousarray(state_obs, dtype=np.float32), pred,
                               *self.weights)
        return out, (spread if self.gaussian else None)
