"""Benchmark GRU training and inference on this machine.

Usage: ``python bench/bench_train.py [--out bench/results/train.json]``; ``--smoke``:
stacks of one model on one thread, a few steps and calls of each, and the start-up
without opening a store (the project's is not a smoke run's to touch, and creating a
scratch one would time 8 s of MLflow schema migrations).

Figures (written to the results file), all measured in the same run:
* training throughput of the **stacked engine** the train stage uses
  (:mod:`hapticguide.models.stacked_training`: ``M`` models as one network, batch
  ``train.batch_size`` each, ``train.threads`` threads) in model-windows/s, for the stack
  sizes the stages train (:func:`stage_stack_sizes`: one stage per protocol and variant,
  its folds x seeds models, once as point models and once with the Gaussian head), next
  to the **eager reference** (one ``ResidualGRU``, ``nn.GRUCell`` stepped in Python,
  ``torch.optim.Adam``, ``clip_grad_norm_``, batch 128, the same threads);
* achieved GFLOP/s of both (analytic FLOPs of the GRU) next to a 1024^3 sgemm on the same
  threads;
* inference latency for one window (8 observed, 12 predicted), batch 1, one thread:
  median and p99, eager, TorchScript, and the compiled kernel the Predictor serves with;
* per-stage start-up cost (import torch + mlflow, open the store);
* projected GRU training time of the paper-scale profile (44 k training windows per fold,
  the same folds, 4 variants, one seed, the 500-epoch cap, batch 128 as the README's
  command sets it: per stage a stack of its folds, point models and Gaussian heads) with
  the stacked engine.
Targets: stacked >= 3x the reference's model-windows/s and >= 40 % of the sgemm GFLOP/s;
paper projection <= 12 h; median inference <= 200 us.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from results_file import bench_parser, parse, sgemm_gflops, write_results
from torch import nn

from hapticguide.config import Params, load_params
from hapticguide.data.features import ModelData
from hapticguide.data.folds import PROTOCOLS, iter_folds, load_folds
from hapticguide.models.gru import ResidualGRU
from hapticguide.models.gru_kernel import GRUKernel
from hapticguide.models.stacked_training import Job, Settings, Stack

OBS, PRED, N_ROBOT, N_STATE, HIDDEN = 8, 12, 5, 3, 64
PAPER_BATCH = 128  # the README's paper-scale command: -S train.batch_size=128
PAPER_SEEDS = 1  # ... and -S train.seeds=1
MIN_STEPS, LATENCY_REPS, LATENCY_WARMUP = 5, 2000, 100
#: smoke run: batches of the reference, stacked steps at least, latency calls and warm-up
SMOKE_BATCHES, SMOKE_MIN_STEPS, SMOKE_REPS, SMOKE_WARMUP = 2, 2, 20, 5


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


def stage_folds(params: Params, folds_file: Path | None) -> tuple[dict[str, int], str]:
    """Folds per protocol, and where they come from: ``folds_file`` (the folds stage's
    output) when it exists, else the counts ``params.yaml`` implies (``folds.seen_folds``;
    the ``unseen`` protocol holds out each participant in turn)."""
    if folds_file is not None and folds_file.is_file():
        folds = load_folds(folds_file)
        return {p: len(list(iter_folds(folds, p))) for p in PROTOCOLS}, str(folds_file)
    return ({"seen": params.folds.seen_folds, "unseen": len(params.sim.participants)},
            "params.yaml")


def stage_stack_sizes(folds: dict[str, int], seeds: int) -> dict[str, int]:
    """Models per stack of a ``train`` stage, per protocol: one stage per protocol and
    variant trains its folds x seeds models as one stack (then the Gaussian heads as a
    second stack of the same size)."""
    return {p: n * seeds for p, n in folds.items()}


def latency_us(call: Callable[[], object], reps: int = LATENCY_REPS,
               warmup: int = LATENCY_WARMUP) -> dict:
    """Median and p99 of ``call()`` in microseconds, after ``warmup`` calls."""
    for _ in range(warmup):  # warm-up (the kernel's first call compiles or loads its cache)
        call()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        call()
        ts.append(time.perf_counter() - t)
    ts = np.sort(ts) * 1e6
    return {"median_us": round(float(np.median(ts)), 1),
            "p99_us": round(float(np.percentile(ts, 99)), 1)}


def inference_latency(model: ResidualGRU, reps: int = LATENCY_REPS,
                      warmup: int = LATENCY_WARMUP) -> dict:
    """One window, batch 1: eager, TorchScript, and the Predictor's compiled kernel."""
    robot, state = torch.randn(1, OBS + PRED, N_ROBOT), torch.randn(1, OBS, N_STATE)
    scripted = torch.jit.script(model)
    kernel = GRUKernel.from_model(model)
    robot_np, state_np = robot[0].numpy(), state[0].numpy()
    with torch.inference_mode():
        calls = {"eager": lambda: model(robot, state, PRED),
                 "torchscript": lambda: scripted(robot, state, PRED),
                 "numba_kernel_serving_path": lambda: kernel(robot_np, state_np, PRED)}
        return {name: latency_us(call, reps, warmup) for name, call in calls.items()}


def stacked_windows_per_s(m: int, batch: int, steps: int, gaussian: bool) -> float:
    """Model-windows/s of ``m`` stacked models (point models, or with the Gaussian head)
    training on random data (warm, timed)."""
    rng = np.random.default_rng(0)

    def data(n: int) -> ModelData:
        return ModelData(rng.uniform(-1, 1, (n, OBS + PRED, N_ROBOT)).astype(np.float32),
                         rng.uniform(-1, 1, (n, OBS, N_STATE)).astype(np.float32),
                         rng.uniform(-1, 1, (n, PRED, N_STATE)).astype(np.float32))

    jobs = [Job(i, data(batch), data(batch)) for i in range(m)]
    stack = Stack(jobs, Settings(HIDDEN, 1e-3, batch, 5.0, 1, 1, gaussian=gaussian),
                  torch.device("cpu"))
    rows = [np.arange(batch)] * m
    active = torch.ones(m, dtype=torch.bool)
    for _ in range(3):
        stack.step(stack.train.batch(rows, batch), active)
    t = time.perf_counter()
    for _ in range(steps):
        stack.step(stack.train.batch(rows, batch), active)
    return m * batch * steps / (time.perf_counter() - t)


def startup_s(open_store: bool = True) -> float:
    """Seconds a fresh process takes to import torch and MLflow and (``open_store``) open
    the project's store."""
    code = ("import time; t = time.perf_counter(); import torch, mlflow;"
            "from hapticguide.pipeline import tracking;"
            f"{'tracking.setup();' if open_store else ''}"
            "print(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return float(out.stdout.strip().splitlines()[-1])


def smoke_profile(params: Params) -> Params:
    """``params`` with the stack sizes of one fold, one participant and one seed (stacks of
    one model), on one thread: on a machine busy with other work, the threads of a second
    one wait for each other for whole seconds."""
    return params.model_copy(update={
        "folds": params.folds.model_copy(update={"seen_folds": 1}),
        "sim": params.sim.model_copy(update={"participants": params.sim.participants[:1]}),
        "train": params.train.model_copy(update={"seeds": 1, "threads": 1})})


def main(argv: Sequence[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--batches", type=int, default=60)
    args = parse(ap, argv, "train")
    params = load_params(args.params)
    min_steps, reps, warmup = MIN_STEPS, LATENCY_REPS, LATENCY_WARMUP
    folds_file: Path | None = Path(params.folds.out)
    if args.smoke:  # the fold counts of the smoke profile, not the workspace's folds
        params, args.batches, folds_file = smoke_profile(params), SMOKE_BATCHES, None
        min_steps, reps, warmup = SMOKE_MIN_STEPS, SMOKE_REPS, SMOKE_WARMUP
    tp = params.train
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    ref_batch = 128

    def reference(threads: int, batch: int = ref_batch) -> float:
        """Windows/s of the eager one-model reference."""
        batches = [(torch.randn(batch, OBS + PRED, N_ROBOT, generator=g),
                    torch.randn(batch, OBS, N_STATE, generator=g),
                    torch.randn(batch, PRED, N_STATE, generator=g))
                   for _ in range(args.batches)]
        torch.set_num_threads(threads)
        train_curve(ResidualGRU(N_ROBOT, N_STATE, HIDDEN), batches[:5], tp.lr, tp.grad_clip)
        _, secs = train_curve(ResidualGRU(N_ROBOT, N_STATE, HIDDEN), batches, tp.lr,
                              tp.grad_clip)
        return len(batches) * batch / secs

    ref_one_thread = reference(1)
    ref_stage_batch = reference(tp.threads, tp.batch_size)
    ref = reference(tp.threads)
    folds, folds_from = stage_folds(params, folds_file)
    stage_sizes = stage_stack_sizes(folds, len(tp.seed_list))
    paper_sizes = stage_stack_sizes(folds, PAPER_SEEDS)
    # (models, batch, Gaussian head): point models of the stages' and the paper's sizes at
    # the stage's, the reference's and the paper's batch; the Gaussian stacks as trained
    cases = {(m, b, False) for m in {*stage_sizes.values(), *paper_sizes.values()}
             for b in {tp.batch_size, ref_batch, PAPER_BATCH}}
    cases |= {(m, tp.batch_size, True) for m in stage_sizes.values()}
    cases |= {(m, PAPER_BATCH, True) for m in paper_sizes.values()}
    stacked = {(m, b, g): stacked_windows_per_s(m, b, max(min_steps,
                                                          args.batches * 32 // (m * b)), g)
               for m, b, g in sorted(cases)}
    mm = sgemm_gflops(tp.threads)
    fpw = flops_per_window()
    training = {
        "reference_eager_batch128": {"windows_per_s": round(ref, 1),
                                     "gflops": round(ref * fpw / 1e9, 2),
                                     "one_thread_windows_per_s": round(ref_one_thread, 1),
                                     f"batch{tp.batch_size}_windows_per_s": round(
                                         ref_stage_batch, 1)},
        "stacked": {f"M{m}_batch{b}{'_gaussian' if g else ''}": {
            "model_windows_per_s": round(w, 1),
            "gflops": round(w * fpw / 1e9, 2),  # the point model's FLOPs (the head's ~1 %)
            "speedup_vs_reference": round(w / ref, 2),
            "speedup_vs_reference_same_batch": round(
                w / (ref if b == ref_batch else ref_stage_batch), 2),
            "share_of_sgemm": round(w * fpw / 1e9 / mm, 3)}
            for (m, b, g), w in stacked.items()},
    }
    torch.set_num_threads(1)
    eager = ResidualGRU(N_ROBOT, N_STATE, HIDDEN).eval()
    latency = inference_latency(eager, reps, warmup)
    torch.set_num_threads(tp.threads)
    start = startup_s(open_store=not args.smoke)
    # paper scale: per protocol and variant one stage, a stack of its folds (one seed) as
    # point models and one with the Gaussian head
    paper_windows, variants = 44_000, len(tp.modalities)
    paper_s = sum(variants * m * paper_windows * 500 / stacked[(m, PAPER_BATCH, g)]
                  for m in paper_sizes.values() for g in (False, True))
    figures = {
        "threads": tp.threads, "batch_size": tp.batch_size, "reference_batch_size": ref_batch,
        "training": training, "stage_stack_sizes": stage_sizes, "folds_from": folds_from,
        "targets": {"speedup": 3.0, "share_of_sgemm": 0.4, "paper_projection_h": 12},
        "sgemm_1024_gflops_same_threads": round(mm, 1), "flops_per_window_train": fpw,
        "inference_batch1_one_thread": latency, "target_median_us": 200,
        "stage_startup_s": round(start, 2),
        "paper_profile_projection": {
            "stacks": f"per protocol and variant: {paper_sizes} models (folds x one "
                      f"seed), point and Gaussian, batch {PAPER_BATCH} (the README's "
                      "paper-scale command)",
            "train_windows_per_fold": paper_windows, "epochs_cap": 500,
            "variants": variants, "gru_training_hours": round(paper_s / 3600, 1),
            "note": "at the 500-epoch cap; early stopping ends most models sooner"},
    }
    write_results(figures, args, params, ("train", "folds", "sim"),
                  threads=(1, tp.threads))


if __name__ == "__main__":
    main()
