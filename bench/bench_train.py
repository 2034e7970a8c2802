"""Benchmark GRU training and inference on this machine.

Usage: ``python bench/bench_train.py [--out bench/results/train.json]``

Figures (written to the results file), all measured in the same run:
* training throughput (windows/s, batch ``train.batch_size``, ``train.threads`` threads) of
  the model as trained (:class:`ResidualGRU`: two ``nn.GRUCell`` stepped in Python), next
  to two alternatives measured as candidates: a fused ``nn.GRU`` encoder and the
  TorchScript-compiled model; the loss curves of all three over the same batches, from
  the same initial weights, must agree within float tolerance;
* achieved GFLOP/s of training (analytic FLOPs of the GRU) next to a 1024^3 matmul;
* the op floor: a training batch reduced to its matrix products and its gate math, timed
  alone, which bounds what any PyTorch-op implementation of the same math can reach;
* inference latency for one window (8 observed, 12 predicted), batch 1, one thread:
  median and p99, eager, TorchScript, and the compiled kernel the Predictor serves with;
* per-stage start-up cost (import torch + mlflow, open the store) against one fold's
  training, the measurement behind running folds inside one stage;
* projected wall time of the paper-scale profile (500 epochs, 6 x 150 sessions).
Targets (issue 4): >= 3x the eager reference, median inference <= 200 us.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from results_file import write_results
from torch import nn

from hapticguide.config import load_params
from hapticguide.models.gru import ResidualGRU
from hapticguide.models.gru_kernel import GRUKernel

OBS, PRED, N_ROBOT, N_STATE, HIDDEN = 8, 12, 5, 3, 64
PAPER_WINDOWS = 55_599  # paper §IV-A


class FusedEncoderGRU(nn.Module):
    """Candidate: the same equations with a fused 2-layer ``nn.GRU`` (weights copied)."""

    def __init__(self, ref: ResidualGRU):
        super().__init__()
        self.gru = nn.GRU(N_ROBOT + N_STATE, HIDDEN, num_layers=2, batch_first=True)
        self.head = nn.Linear(HIDDEN, N_STATE)
        with torch.no_grad():
            for cell, k in ((ref.cell1, 0), (ref.cell2, 1)):
                for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
                    getattr(self.gru, f"{name}_l{k}").copy_(getattr(cell, name))
            self.head.load_state_dict(ref.head.state_dict())

    def forward(self, robot: torch.Tensor, state_obs: torch.Tensor, pred: int) -> torch.Tensor:
        obs = state_obs.shape[1]
        seq, h = self.gru(torch.cat([robot[:, :obs], state_obs], dim=-1))
        y = self.head(seq[:, -1]) + state_obs[:, -1]
        outs = [y]
        for t in range(obs, obs + pred - 1):
            step, h = self.gru(torch.cat([robot[:, t], y], dim=-1).unsqueeze(1), h)
            y = self.head(step[:, 0]) + y
            outs.append(y)
        return torch.stack(outs, dim=1)


def flops_per_window() -> float:
    """Forward multiply-adds x 2 of both cells and the head over 19 steps; training ~3x."""
    gru = lambda i: 3 * (i * HIDDEN + HIDDEN * HIDDEN) * 2  # noqa: E731
    step = gru(N_ROBOT + N_STATE) + gru(HIDDEN) + 2 * HIDDEN * N_STATE
    return 3 * step * (OBS + PRED - 1)


def train_curve(model: nn.Module, batches: list, lr: float, clip: float) -> tuple[list, float]:
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    t = time.perf_counter()
    for robot, state, target in batches:
        opt.zero_grad()
        loss = torch.mean((model(robot, state, PRED) - target) ** 2)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        opt.step()
        losses.append(loss.item())
    return losses, time.perf_counter() - t


def matmul_gflops(n: int = 1024, reps: int = 10) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def latency_us(call, reps: int = 2000) -> dict:
    """Median and p99 of ``call()`` in microseconds, after 100 warm-up calls."""
    for _ in range(100):  # warm-up (the kernel's first call compiles or loads its cache)
        call()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        call()
        ts.append(time.perf_counter() - t)
    ts = np.sort(ts) * 1e6
    return {"median_us": round(float(np.median(ts)), 1),
            "p99_us": round(float(np.percentile(ts, 99)), 1)}


def inference_latency(model: ResidualGRU) -> dict:
    """One window, batch 1: eager, TorchScript, and the Predictor's compiled kernel."""
    robot, state = torch.randn(1, OBS + PRED, N_ROBOT), torch.randn(1, OBS, N_STATE)
    scripted = torch.jit.script(model)
    kernel = GRUKernel.from_model(model)
    robot_np, state_np = robot[0].numpy(), state[0].numpy()
    with torch.inference_mode():
        return {"eager": latency_us(lambda: model(robot, state, PRED)),
                "torchscript": latency_us(lambda: scripted(robot, state, PRED)),
                "numba_kernel_serving_path": latency_us(
                    lambda: kernel(robot_np, state_np, PRED))}


def op_floor_s(batch: int, reps: int = 20) -> dict[str, float]:
    """Seconds per training batch of the unavoidable PyTorch ops of the same math, alone.

    ``gemm``: per recurrent step the model has 5 linear maps (two per GRU cell, the head);
    training needs 3 products for each (forward, input gradient, weight gradient): 285
    ``torch.mm`` calls per batch at their real shapes. ``gates``: the elementwise gate math
    of both cells written with the fewest ops PyTorch offers (forward: add, sigmoid,
    addcmul, tanh, lerp; a hand-derived backward: 12 more), 19 steps. Any implementation
    that issues PyTorch ops per step (eager, TorchScript, a hand-written backward) needs at
    least ``gemm + gates``; only a fused custom kernel could go below it.
    """
    g = 3 * HIDDEN
    shapes = [(N_ROBOT + N_STATE, g), (HIDDEN, g), (HIDDEN, g), (HIDDEN, g), (HIDDEN, N_STATE)]
    ops = []
    for fan_in, fan_out in shapes:
        x, w, dy = torch.randn(batch, fan_in), torch.randn(fan_out, fan_in), \
            torch.randn(batch, fan_out)
        ops += [(x, w.t()), (dy, w), (dy.t(), x)]  # y = x W^T, dx = dy W, dW = dy^T x
    outs = [torch.empty(a.shape[0], b.shape[1]) for a, b in ops]
    gi, gh, h, dh = (torch.randn(batch, g), torch.randn(batch, g),
                     torch.randn(batch, HIDDEN), torch.randn(batch, HIDDEN))
    steps = OBS + PRED - 1

    def gemms() -> None:
        for _ in range(steps):
            for (a, b), o in zip(ops, outs, strict=True):
                torch.mm(a, b, out=o)

    def gates() -> None:
        hid = HIDDEN
        for _ in range(2 * steps):
            rz = torch.sigmoid(gi[:, : 2 * hid] + gh[:, : 2 * hid])
            r, z = rz[:, :hid], rz[:, hid:]
            n = torch.tanh(torch.addcmul(gi[:, 2 * hid:], r, gh[:, 2 * hid:]))
            torch.lerp(n, h, z)
            dn = dh * (1 - z)
            dz = dh * (h - n)
            dn_pre = dn * (1 - n * n)
            dr = dn_pre * gh[:, 2 * hid:]
            d_gh_n = dn_pre * r
            drz = torch.cat([dr, dz], dim=1) * rz * (1 - rz)
            torch.cat([drz, dn_pre], dim=1)
            torch.cat([drz, d_gh_n], dim=1)
            dh * z

    out = {}
    for name, fn in (("gemm", gemms), ("gates", gates)):
        fn()
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        out[name] = (time.perf_counter() - t) / reps
    return out


def startup_s() -> float:
    code = ("import time; t = time.perf_counter(); import torch, mlflow;"
            "from hapticguide import tracking; tracking.setup();"
            "print(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--batches", type=int, default=60)
    ap.add_argument("--out", default="bench/results/train.json")
    args = ap.parse_args()
    tp = load_params(args.params).train
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    batches = [(torch.randn(tp.batch_size, OBS + PRED, N_ROBOT, generator=g),
                torch.randn(tp.batch_size, OBS, N_STATE, generator=g),
                torch.randn(tp.batch_size, PRED, N_STATE, generator=g))
               for _ in range(args.batches)]
    torch.set_num_threads(tp.threads)
    ref = ResidualGRU(N_ROBOT, N_STATE, HIDDEN)
    init = {k: v.clone() for k, v in ref.state_dict().items()}
    fused = FusedEncoderGRU(ref)
    scripted = ResidualGRU(N_ROBOT, N_STATE, HIDDEN)
    scripted.load_state_dict(init)
    scripted = torch.jit.script(scripted)
    results, curves = {}, {}
    for model in (ref, fused, scripted):
        train_curve(model, batches[:5], tp.lr, tp.grad_clip)  # warm-up (also for the JIT)
    for name in ("model_cells", "fused_nn_gru", "torchscript"):
        fresh = ResidualGRU(N_ROBOT, N_STATE, HIDDEN)
        fresh.load_state_dict(init)
        m = {"model_cells": fresh, "fused_nn_gru": FusedEncoderGRU(fresh),
             "torchscript": torch.jit.script(fresh)}[name]
        losses, secs = train_curve(m, batches, tp.lr, tp.grad_clip)
        wps = len(batches) * tp.batch_size / secs
        curves[name] = losses
        results[name] = {"windows_per_s": round(wps, 1),
                         "gflops": round(wps * flops_per_window() / 1e9, 3)}
    base = results["model_cells"]["windows_per_s"]
    for name in results:
        results[name]["speedup_vs_cells"] = round(results[name]["windows_per_s"] / base, 2)
        results[name]["max_loss_diff"] = float(np.max(np.abs(np.subtract(
            curves[name], curves["model_cells"]))))
    torch.set_num_threads(1)
    eager = ResidualGRU(N_ROBOT, N_STATE, HIDDEN).eval()
    latency = inference_latency(eager)
    torch.set_num_threads(tp.threads)
    floor = op_floor_s(tp.batch_size)
    torch.set_num_threads(1)
    mm = matmul_gflops()
    start = startup_s()
    params = load_params(args.params)
    our_windows = None
    manifest = Path(params.windows.out_dir) / "manifest.json"
    if manifest.is_file():
        our_windows = json.loads(manifest.read_text())["total_windows"]
    train_share = 0.8 * 0.85  # training sessions of a fold (k-fold share x (1 - val share))
    fold_runs = (params.folds.seen_folds + len(params.sim.participants)) * len(
        tp.modalities)
    paper_s = fold_runs * 500 * PAPER_WINDOWS * train_share / base
    figures = {
        "threads": tp.threads, "batch_size": tp.batch_size, "batches": len(batches),
        "training": results, "target_speedup": 3.0,
        "op_floor": {
            "gemm_ms_per_batch": round(floor["gemm"] * 1e3, 2),
            "gates_ms_per_batch": round(floor["gates"] * 1e3, 2),
            "reference_ms_per_batch": round(tp.batch_size / base * 1e3, 2),
            "gemm_gflops": round(flops_per_window() * tp.batch_size / floor["gemm"] / 1e9, 1),
            "max_speedup_gemm_only": round(tp.batch_size / base / floor["gemm"], 2),
            "max_speedup_pytorch_ops": round(
                tp.batch_size / base / (floor["gemm"] + floor["gates"]), 2),
            "what": "the matrix products (285 torch.mm) and the gate math (fewest ops, "
                    "forward and hand-derived backward) of one batch, timed alone: a lower "
                    "bound on the batch time of any implementation built from PyTorch ops "
                    "(loss, Adam and clipping not even counted)"},
        "matmul_1024_gflops": round(mm, 1), "flops_per_window_train": flops_per_window(),
        "inference_batch1_one_thread": latency, "target_median_us": 200,
        "stage_startup_s": round(start, 2),
        "one_fold_default_profile_s": (round(params.train.epochs * our_windows * train_share
                                             / base, 1) if our_windows else None),
        "paper_profile_projection": {
            "fold_runs": fold_runs, "epochs": 500, "windows": PAPER_WINDOWS,
            "gru_training_hours": round(paper_s / 3600, 1),
            "dominated_by": "GRU training: the 19-step recurrence's matrix products (about "
                            "a third of a batch, see op_floor) and its per-step gate math "
                            "and autograd bookkeeping"},
    }
    write_results(figures, args.out)


if __name__ == "__main__":
    main()
