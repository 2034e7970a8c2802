"""Benchmark the streaming predictor: latency per 4 Hz tick, one thread.

Usage: ``python bench/bench_predict.py [--model models/gru/seen-R/fold-0.pt] [--out ...]``

Figures (written to the results file), for every variant whose checkpoint exists under
``train.models_dir`` (fold 0 of ``seen``; R and R+H at least after ``dvc repro``):
* per-tick latency of :meth:`Predictor.push` + :meth:`Predictor.predict` on the ticks of a
  recorded session (the first synced session, else a synthetic walk): median and p99;
* the network's share: the same calls' time inside the compiled GRU kernel, and the rest
  (features, normalization, world transform) as the share outside the network;
* for depth variants, the VAE encoding of the tick's frame is part of the tick and counted
  outside the GRU.
Target (issue 6): median per tick under 1 ms.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from results_file import write_results

from hapticguide.config import load_params
from hapticguide.data.features import DISPLAY
from hapticguide.serving.predictor import Predictor, RobotPlan
from hapticguide.serving.replay import ticks_of
from hapticguide.serving.ticks import Tick


def session_ticks(synced_dir: Path, n: int) -> tuple[list[Tick], str]:
    """The ticks of the first synced session, else ``n`` ticks of a synthetic walk."""
    files = sorted(synced_dir.glob("*/*.parquet"))
    if files:
        ticks = ticks_of(pq.read_table(files[0]))
        src = str(files[0])
    else:
        t = np.arange(n)
        yaw = 0.02 * t
        xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], -1) * 0.1, axis=0)
        ticks = [Tick(int(i * 250_000_000), np.array([*xy[i], yaw[i]]),
                      np.array([*(xy[i] - 0.7), yaw[i]]), np.array([0.38, 0.42]),
                      np.array([0.02, 0.01]), np.ones((24, 32), np.uint16) * 2000)
                 for i in range(n)]
        src = "synthetic walk"
    return ticks, src


class TimedKernel:
    """Wraps the predictor's kernel to add up the time spent inside it."""

    def __init__(self, kernel):
        self.kernel, self.seconds = kernel, 0.0

    def __call__(self, *args):
        t = time.perf_counter()
        out = self.kernel(*args)
        self.seconds += time.perf_counter() - t
        return out


def bench_variant(pr: Predictor, ticks: list[Tick], reps: int) -> dict:
    """Per-tick latency of ``reps`` predictions, cycling through the session's ticks.

    Each cycle starts a fresh predictor on the same weights, as a new stream would.
    """
    pred, last = pr.pred, len(ticks) - pr.pred - 1
    if last <= pr.obs:
        raise SystemExit(f"session too short for a prediction: {len(ticks)} ticks")
    timed = TimedKernel(pr.kernel)
    robot, wheels = np.stack([k.robot for k in ticks]), np.stack([k.wheels for k in ticks])
    plans = [RobotPlan(robot[i + 1: i + 1 + pred], wheels[i + 1: i + 1 + pred])
             for i in range(last)]
    total, inside = [], []
    while len(total) < reps:
        stream = Predictor(timed, pr.config, pr.norm, pr.vae)
        for i, plan in enumerate(plans):
            before = timed.seconds
            t = time.perf_counter()
            if stream.push(ticks[i]):
                stream.predict(plan)
                total.append(time.perf_counter() - t)
                inside.append(timed.seconds - before)
    total_us, inside_us = np.array(total[:reps]) * 1e6, np.array(inside[:reps]) * 1e6
    return {"ticks_timed": int(total_us.size),
            "median_us": round(float(np.median(total_us)), 1),
            "p99_us": round(float(np.percentile(total_us, 99)), 1),
            "gru_kernel_median_us": round(float(np.median(inside_us)), 1),
            "share_outside_network": round(float(1 - inside_us.sum() / total_us.sum()), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--protocol", default="seen")
    ap.add_argument("--ticks", type=int, default=3000, help="timed ticks per variant")
    ap.add_argument("--out", default="bench/results/predict.json")
    args = ap.parse_args()
    params = load_params(args.params)
    torch.set_num_threads(1)
    ticks, src = session_ticks(Path(params.ingest.out_dir), 200)
    variants = {}
    for modality in params.train.modalities:
        ckpt = Path(params.train.models_dir) / f"{args.protocol}-{modality}" / "fold-0.pt"
        vae = Path(params.vae.models_dir) / args.protocol / "fold-0.pt"
        if not ckpt.is_file():
            variants[DISPLAY[modality]] = {"skipped": f"no checkpoint {ckpt} (run dvc repro)"}
            continue
        pr = Predictor.load(ckpt, vae if "D" in modality else None)
        bench_variant(pr, ticks, 200)  # warm-up: compiles or loads the kernel cache
        variants[DISPLAY[modality]] = bench_variant(pr, ticks, args.ticks)
    write_results({"threads": 1, "session": src, "variants": variants,
                   "target_median_us": 1000}, args.out)


if __name__ == "__main__":
    main()
