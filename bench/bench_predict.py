"""Benchmark the streaming predictor: latency per 4 Hz tick, one thread.

Usage: ``python bench/bench_predict.py [--protocol seen] [--ticks 3000] [--out ...]``
after ``dvc repro``; ``--smoke``: untrained models of every variant on a tiny synthetic
data set built in a temporary folder (``bench/scratch.py``), 60 ticks each.

Figures (written to the results file), for every variant of ``train.modalities`` whose
checkpoint exists (fold 0, first seed of ``--protocol``, where the ``train`` stage writes
it: ``<train.models_dir>/<protocol>-<modality>/fold-0-seed-<s>.pt``; depth variants also
need the fold's VAE, ``<vae.models_dir>/<protocol>/fold-0.pt``):
* per-tick latency of :meth:`Predictor.push` + :meth:`Predictor.predict` on the ticks of a
  recorded session (the first synced session, else a synthetic walk): median and p99;
* the network's share: the same calls' time inside the compiled GRU kernel, and the rest
  (features, normalization, world transform) as the share outside the network;
* for depth variants, the VAE encoding of the tick's frame is part of the tick and counted
  outside the GRU.
A variant without its checkpoints is listed as skipped; with none at all the script exits
non-zero and writes nothing. Target (issue 6): median per tick under 1 ms.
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
from results_file import bench_parser, nothing_measured, parse, write_results

from hapticguide import registry
from hapticguide.config import Params, load_params
from hapticguide.models.fold_model import checkpoint_path
from hapticguide.models.gru_kernel import GRUKernel
from hapticguide.pipeline.depth_latents import vae_path
from hapticguide.serving.predictor import Predictor, RobotPlan
from hapticguide.serving.replay import ticks_of
from hapticguide.serving.ticks import Tick

WARMUP_TICKS = 200


def session_ticks(params: Params, n: int) -> tuple[list[Tick], str]:
    """The ticks of the first synced session, else ``n`` ticks of a synthetic walk (with
    depth frames of ``ingest.depth_size``, the VAE's input)."""
    files = sorted(Path(params.windows.synced_dir).glob("*/*.parquet"))
    if files:
        return ticks_of(pq.read_table(files[0])), str(files[0])
    width, height = params.ingest.depth_size
    t = np.arange(n)
    yaw = 0.02 * t
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], -1) * 0.1, axis=0)
    ticks = [Tick(int(i * 250_000_000), np.array([*xy[i], yaw[i]]),
                  np.array([*(xy[i] - 0.7), yaw[i]]), np.array([0.38, 0.42]),
                  {registry.HAPTIC.letter: np.array([0.02, 0.01])},
                  np.full((height, width), 2000, np.uint16))
             for i in range(n)]
    return ticks, "synthetic walk"


class TimedKernel:
    """Wraps a predictor's compiled kernel to add up the time spent inside it."""

    def __init__(self, kernel: GRUKernel) -> None:
        self.kernel, self.seconds = kernel, 0.0

    def predict(self, robot: np.ndarray, state_obs: np.ndarray,
                pred: int) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`GRUKernel.predict`, timed (what :class:`Predictor` calls)."""
        t = time.perf_counter()
        out = self.kernel.predict(robot, state_obs, pred)
        self.seconds += time.perf_counter() - t
        return out


def bench_variant(pr: Predictor, ticks: list[Tick], reps: int) -> dict:
    """Per-tick latency of ``reps`` predictions, cycling through the session's ticks.

    Each cycle starts a fresh predictor on the same weights, as a new stream would, and
    times its kernel through :class:`TimedKernel`.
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
        stream = Predictor(pr.net, pr.config, pr.norm, pr.vae)
        stream.kernel = timed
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


def bench_variants(params: Params, protocol: str, reps: int, warmup: int) -> dict:
    """:func:`bench_variant` of every variant of ``train.modalities`` that has its models;
    the others say which file they lack."""
    ticks, src = session_ticks(params, 200)
    seed = params.train.seed_list[0]
    variants: dict[str, dict] = {}
    for modality in params.train.modalities:
        ckpt = checkpoint_path(params, protocol, modality, 0, seed)
        vae = (vae_path(params.vae.models_dir, protocol, 0)
               if registry.variant(modality).frames else None)
        missing = [p for p in (ckpt, vae) if p is not None and not p.is_file()]
        if missing:
            variants[registry.label(modality)] = {"skipped": f"no checkpoint {missing[0]} "
                                                      "(run dvc repro)"}
            continue
        pr = Predictor.load(ckpt, vae)
        bench_variant(pr, ticks, warmup)  # warm-up: compiles or loads the kernel cache
        variants[registry.label(modality)] = bench_variant(pr, ticks, reps)
    if all("skipped" in v for v in variants.values()):
        nothing_measured("no variant has its checkpoints: " + "; ".join(
            f"{name}: {v['skipped']}" for name, v in variants.items()))
    return {"threads": 1, "session": src, "protocol": protocol, "seed": seed,
            "variants": variants, "target_median_us": 1000}


def smoke_models(params: Params, protocol: str) -> None:
    """Untrained checkpoints of every variant (and the depth variants' VAE), fold 0."""
    for modality in params.train.modalities:
        scratch.random_gru(params, protocol, modality, 0, params.train.seed_list[0])
    scratch.random_vae(params, protocol, 0)


def main(argv: Sequence[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--protocol", default="seen")
    ap.add_argument("--ticks", type=int, default=3000, help="timed ticks per variant")
    args = parse(ap, argv, "predict")
    params = load_params(args.params)
    torch.set_num_threads(1)
    if not args.smoke:
        figures = bench_variants(params, args.protocol, args.ticks, WARMUP_TICKS)
    else:
        with tempfile.TemporaryDirectory(prefix="bench_predict-") as tmp:
            params = scratch.tiny_workspace(params, Path(tmp))
            smoke_models(params, args.protocol)
            figures = bench_variants(params, args.protocol, reps=60, warmup=20)
    write_results(figures, args, params, ("ingest", "windows", "vae", "train"), threads=(1,))


if __name__ == "__main__":
    main()
