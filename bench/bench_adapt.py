"""Benchmark :meth:`Predictor.adapt`: seconds to adapt to a new user from one session.

Usage: ``python bench/bench_adapt.py [--out bench/results/adapt.json]`` after ``dvc repro``;
``--smoke``: untrained models on a tiny synthetic data set built in a temporary folder
(``bench/scratch.py``), 4 adaptation steps.

For each held-out participant of the ``unseen`` protocol, the fold's R model of the first
seed of ``train.seeds`` (never trained on that person) adapts on the participant's first
session in recording order, with the ``adapt`` section's settings and each layer choice.
Figures: windows, wall seconds (median, max, on ``train.threads`` threads), whether the
adapted weights were adopted, and the held-back loss before and after. A fold without its
checkpoint is listed as skipped; with none at all (or no window shards or folds) the
script exits non-zero and writes nothing. Target: under 2 s for one session of ticks.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import scratch
import torch
from results_file import bench_parser, nothing_measured, parse, require_inputs, write_results

from hapticguide.config import Params, load_params
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.models.fold_model import checkpoint_path
from hapticguide.pipeline.adapt import recording_order
from hapticguide.serving.predictor import Predictor
from hapticguide.serving.replay import ticks_of

TARGET_S = 2.0
LAYERS = ("head", "last", "all")
#: adaptation steps of a smoke run (every second one validated)
SMOKE_STEPS = 4


def adapt_runs(params: Params) -> dict:
    """Every (held-out participant, layer choice) adaptation, timed; the figures."""
    require_inputs({"window shards": Path(params.windows.out_dir),
                    "folds": Path(params.folds.out)},
                   "run dvc repro up to the train stage, or use --smoke")
    torch.set_num_threads(params.train.threads)
    wa = window_arrays(load_windows(params.windows.out_dir))
    a, seed = params.adapt, params.train.seed_list[0]
    runs, skipped = [], []
    for fold in iter_folds(load_folds(params.folds.out), "unseen"):
        ckpt = checkpoint_path(params, "unseen", "R", fold.fold, seed)
        if not ckpt.is_file():
            skipped.append(str(ckpt))
            continue
        first = recording_order(wa, fold.test)[0]
        participant, session = first.split("/")
        ticks = ticks_of(pq.read_table(Path(params.windows.synced_dir) / participant
                                       / f"{session}.parquet"))
        for layers in LAYERS:
            pred = Predictor.load(ckpt)
            t0 = time.perf_counter()
            r = pred.adapt(ticks, layers=layers, max_steps=a.max_steps, eval_every=a.eval_every,
                           lr=a.lr, batch_size=a.batch_size, grad_clip=params.train.grad_clip,
                           val_fraction=a.val_fraction)
            runs.append({"participant": participant, "session": session, "layers": layers,
                         "ticks": len(ticks), "train_windows": r.train_windows,
                         "val_windows": r.val_windows, "adopted": r.adopted,
                         "val_loss_before": r.val_loss_before, "val_loss_after": r.val_loss_after,
                         "seconds": time.perf_counter() - t0})
    if not runs:
        nothing_measured(f"no unseen R checkpoint of seed {seed} (missing: {', '.join(skipped)};"
                         " run dvc repro, or use --smoke)")
    seconds = np.array([r["seconds"] for r in runs])
    return {"threads": params.train.threads, "seed": seed, "max_steps": a.max_steps,
            "median_s": float(np.median(seconds)), "max_s": float(seconds.max()),
            "target_s": TARGET_S, "meets_target": bool(seconds.max() < TARGET_S),
            "adopted_share": float(np.mean([r["adopted"] for r in runs])),
            "skipped_checkpoints": skipped, "runs": runs}


def smoke_workspace(params: Params, root: Path) -> Params:
    """A tiny workspace with an untrained unseen R model per fold; a few adaptation steps."""
    params = scratch.tiny_workspace(params, root, ticks=80)  # room for a validation quarter
    for fold in iter_folds(load_folds(params.folds.out), "unseen"):
        scratch.random_gru(params, "unseen", "R", fold.fold, params.train.seed_list[0])
    return params.model_copy(update={"adapt": params.adapt.model_copy(
        update={"max_steps": SMOKE_STEPS, "eval_every": 2})})


def main(argv: Sequence[str] | None = None) -> None:
    args = parse(bench_parser(__doc__), argv, "adapt")
    params = load_params(args.params)
    if not args.smoke:
        figures = adapt_runs(params)
    else:
        with tempfile.TemporaryDirectory(prefix="bench_adapt-") as tmp:
            params = smoke_workspace(params, Path(tmp))
            figures = adapt_runs(params)
    write_results(figures, args, params, ("adapt", "train", "windows", "folds"),
                  threads=(params.train.threads,))


if __name__ == "__main__":
    main()
