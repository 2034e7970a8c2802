"""Benchmark one training step of the depth VAE in both memory layouts.

Usage: ``python bench/bench_vae.py [--out bench/results/vae.json]``; ``--smoke``: 2 timed
steps of batch 8 on one thread.

The ``vae`` stage's model and settings (64x48 frames, ``vae.batch_size``, Adam,
``vae.threads`` threads) on random frames: milliseconds per step (forward, masked loss,
backward, Adam) with NCHW weights and batches and with channels-last (NHWC), which
``fit_vae`` uses; frames per second and GFLOP/s of each (analytic FLOPs of the
convolutions, training ~3x forward) next to a 1024^3 sgemm on the same threads. The two
layouts alternate, twice each, so a drift of the machine's speed hits both.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch
from results_file import bench_parser, parse, sgemm_gflops, write_results

from hapticguide.config import load_params
from hapticguide.models.vae import DEFAULT_CHANNELS, DepthVAE

STEPS, WARMUP, SGEMM_REPS = 60, 10, 40
#: smoke run: timed and warm-up steps, batch, sgemm repetitions
SMOKE_STEPS, SMOKE_WARMUP, SMOKE_BATCH, SMOKE_SGEMM_REPS = 2, 1, 8, 2


def conv_flops_per_frame(height: int, width: int) -> float:
    """Multiply-adds x 2 of the encoder convolutions and their mirrored decoder, x 3."""
    macs, h, w, prev = 0, height, width, 1
    for c in DEFAULT_CHANNELS:
        h, w = (h + 2 - 4) // 2 + 1, (w + 2 - 4) // 2 + 1
        macs += h * w * c * prev * 16
        prev = c
    return 3 * 2 * 2 * macs


def step_ms(nhwc: bool, batch: int, height: int, width: int, steps: int = STEPS,
            warmup: int = WARMUP) -> float:
    """Milliseconds per training step after ``warmup`` steps, in one memory layout."""
    torch.manual_seed(0)
    layout = torch.channels_last if nhwc else torch.contiguous_format
    model = DepthVAE(height, width).to(memory_format=layout)
    x = torch.rand(batch, 1, height, width).contiguous(memory_format=layout)
    mask = x > 0.1
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for i in range(warmup + steps):
        if i == warmup:
            t = time.perf_counter()
        loss = DepthVAE.loss(x, mask, model(x)).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return (time.perf_counter() - t) / steps * 1e3


def main(argv: Sequence[str] | None = None) -> None:
    args = parse(bench_parser(__doc__), argv, "vae")
    params = load_params(args.params)
    steps, warmup, sgemm_reps = STEPS, WARMUP, SGEMM_REPS
    if args.smoke:
        params = params.model_copy(update={"vae": params.vae.model_copy(
            update={"batch_size": SMOKE_BATCH, "threads": 1})})
        steps, warmup, sgemm_reps = SMOKE_STEPS, SMOKE_WARMUP, SMOKE_SGEMM_REPS
    width, height = params.ingest.depth_size
    batch, threads = params.vae.batch_size, params.vae.threads
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    runs: dict[str, list[float]] = {"nchw": [], "nhwc": []}
    for _ in range(2):
        for name in runs:
            runs[name].append(step_ms(name == "nhwc", batch, height, width, steps, warmup))
    flops = conv_flops_per_frame(height, width) * batch
    sgemm = sgemm_gflops(threads, sgemm_reps)
    figures = {"threads": threads, "frame": [height, width], "batch_size": batch,
               "sgemm_1024_gflops_same_threads": round(sgemm, 1)}
    for name, ms in runs.items():
        best = min(ms)
        figures[name] = {"ms_per_step": [round(v, 1) for v in ms],
                         "frames_per_s": round(batch / best * 1e3, 1),
                         "gflops": round(flops / best / 1e6, 1),
                         "share_of_sgemm": round(flops / best / 1e6 / sgemm, 3)}
    figures["nhwc_speedup"] = round(min(runs["nchw"]) / min(runs["nhwc"]), 2)
    write_results(figures, args, params, ("ingest", "vae"), threads=(threads,))


if __name__ == "__main__":
    main()
