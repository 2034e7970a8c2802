"""Benchmark :meth:`Predictor.adapt`: seconds to adapt to a new user from one session.

Usage: ``python bench/bench_adapt.py [--out bench/results/adapt.json]`` after ``dvc repro``.

For each held-out participant of the ``unseen`` protocol, the fold's seed-1 R model (never
trained on that person) adapts on the participant's first session in recording order, with
the ``adapt`` section's settings and each layer choice. Figures: windows, wall seconds
(median, max, on ``train.threads`` threads), whether the adapted weights were adopted, and
the held-back loss before and after. Target: under 2 s for one session of ticks.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from results_file import write_results

from hapticguide.config import load_params
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.pipeline.adapt import recording_order
from hapticguide.pipeline.train import checkpoint_path
from hapticguide.serving.predictor import Predictor
from hapticguide.serving.replay import ticks_of

TARGET_S = 2.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--out", default="bench/results/adapt.json")
    args = ap.parse_args()
    params = load_params(args.params)
    torch.set_num_threads(params.train.threads)
    wa = window_arrays(load_windows(params.windows.out_dir))
    a = params.adapt
    runs = []
    for fold in iter_folds(load_folds(params.folds.out), "unseen"):
        first = recording_order(wa, fold["test"])[0]
        participant, session = first.split("/")
        ticks = ticks_of(pq.read_table(Path(params.windows.synced_dir) / participant
                                       / f"{session}.parquet"))
        ckpt = checkpoint_path(params, "unseen", "R", int(fold["fold"]), 1)
        for layers in ("head", "last", "all"):
            pred = Predictor.load(ckpt)
            t0 = time.perf_counter()
            r = pred.adapt(ticks, layers=layers, max_steps=a.max_steps, eval_every=a.eval_every,
                           lr=a.lr, batch_size=a.batch_size, val_fraction=a.val_fraction)
            runs.append({"participant": participant, "session": session, "layers": layers,
                         "ticks": len(ticks), "train_windows": r.train_windows,
                         "val_windows": r.val_windows, "adopted": r.adopted,
                         "val_loss_before": r.val_loss_before, "val_loss_after": r.val_loss_after,
                         "seconds": time.perf_counter() - t0})
    seconds = np.array([r["seconds"] for r in runs])
    write_results({"machine": {"cpu_count": torch.get_num_threads(),
                               "platform": platform.platform()},
                   "threads": params.train.threads, "max_steps": a.max_steps,
                   "median_s": float(np.median(seconds)), "max_s": float(seconds.max()),
                   "target_s": TARGET_S, "meets_target": bool(seconds.max() < TARGET_S),
                   "adopted_share": float(np.mean([r["adopted"] for r in runs])),
                   "runs": runs}, args.out)


if __name__ == "__main__":
    main()
