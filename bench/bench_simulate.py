"""Benchmark the simulated recorder: depth render rate, sessions per minute, projections.

Usage: ``python bench/bench_simulate.py [--sessions N] [--out bench/results/simulate.json]``;
``--smoke``: 5 rendered frames, one 6 s session of each of two participants on one worker.

Measures on this machine (figures written to the results file):
* depth frames rendered per second on one core (the renderer alone, with noise);
* sessions per minute with ``sim.workers`` processes, on N sessions of the default profile;
* projected wall time and disk size of the default and of the paper-scale profile
  (6 participants x 150 sessions), from the measured per-session cost and size.
Target (issue 2): the default profile generates in under 2 minutes on 2 cores.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scratch
from results_file import bench_parser, parse, positive_int, write_results

from hapticguide.config import load_params
from hapticguide.sim.depth import BodyShape, BodyState, CameraModel, DepthCamera
from hapticguide.sim.simulate import run_simulation

PAPER_SESSIONS_PER_PARTICIPANT = 150
DEPTH_FRAMES, SMOKE_DEPTH_FRAMES = 100, 5


def depth_fps(frames: int = DEPTH_FRAMES) -> float:
    """Depth frames rendered per second (with noise), one core, after one warm-up frame."""
    cam = DepthCamera(CameraModel(), 6.0)
    rng = np.random.default_rng(0)
    body = BodyState(x=2.2, y=3.1, yaw=0.0, lean_m=0.01, shoulder=(2.2, 2.95, 1.42),
                     hand=(2.65, 3.0, 0.85))
    cam.render((3.0, 3.0, 0.0), body, BodyShape(), rng)  # warm-up
    t = time.perf_counter()
    for _ in range(frames):
        cam.render((3.0, 3.0, 0.0), body, BodyShape(), rng)
    return frames / (time.perf_counter() - t)


def main(argv: Sequence[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--sessions", type=positive_int, default=2,
                    help="sessions per participant to time")
    args = parse(ap, argv, "simulate")

    params = load_params(args.params)
    fps = depth_fps(SMOKE_DEPTH_FRAMES if args.smoke else DEPTH_FRAMES)
    sim = {"sessions_per_participant": args.sessions}
    if args.smoke:  # one short session of each of two participants, no process pool
        sim = {"participants": params.sim.participants[:2], "sessions_per_participant": 1,
               "duration_s": scratch.SMOKE_SESSION_S, "workers": 1}
    with tempfile.TemporaryDirectory(prefix="bench_simulate-") as tmp:
        timed = scratch.sim_profile(params, Path(tmp), **sim)
        t = time.perf_counter()
        results = run_simulation(timed, progress=False)
        wall = time.perf_counter() - t
    n = len(results)
    per_session_s = wall / n
    mean_bytes = sum(r.bytes for r in results) / n
    mean_dur = sum(r.duration_s for r in results) / n
    n_part = len(params.sim.participants)
    default_n = n_part * params.sim.sessions_per_participant
    paper_n = n_part * PAPER_SESSIONS_PER_PARTICIPANT
    figures = {
        "workers": timed.sim.workers,
        "depth_frames_per_s_one_core": round(fps, 1),
        "timed_sessions": n,
        "timed_wall_s": round(wall, 2),
        "sessions_per_minute": round(60 / per_session_s, 1),
        "mean_session_duration_s": round(mean_dur, 1),
        "mean_session_mib": round(mean_bytes / 2**20, 2),
        "default_profile": {"sessions": default_n,
                            "projected_wall_s": round(default_n * per_session_s, 1),
                            "projected_disk_gib": round(default_n * mean_bytes / 2**30, 2),
                            "target_wall_s": 120},
        "paper_profile": {"sessions": paper_n,
                          "projected_wall_s": round(paper_n * per_session_s, 1),
                          "projected_disk_gib": round(paper_n * mean_bytes / 2**30, 2)},
    }
    write_results(figures, args, timed, ("sim",), threads=(1,))


if __name__ == "__main__":
    main()
