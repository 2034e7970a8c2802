"""Benchmark ``hapticguide serve``: latency from the last message a tick needs to its
published prediction, over DDS on the loopback interface.

Usage: ``python bench/bench_serve.py [--rate 2] [--sessions 3] [--out ...]``;
``--smoke``: one 10 s session at 8x, the tiny workspace's models.

``--sessions`` simulated sessions of the default profile are played, each into a fresh
:class:`~hapticguide.serving.serve.LiveServer` polling in a thread of the same process
(``hapticguide play``'s code, at ``--rate`` times real time), for R and R+D and for both
robot plans. The models are untrained, at the ``train`` stage's size (and, for R+D, the
``vae`` stage's network at ``ingest.depth_size``), written by ``bench/scratch.py``: the
time does not depend on the weights.

A prediction's latency runs from just before the player wrote the sample that completed
its tick (with ``--plan hold`` the tick itself, with ``--plan recorded`` the
tick 3 s later whose arrival closes the recorded future) to the moment the node had
published all of that tick's messages. Player and node share one interpreter, so the
node also waits for the player's turns of the GIL: an upper bound on a node alone.

Where the time goes (:func:`latency_parts`): ``delivery_and_wait``, from the write to the
node waking with the sample (DDS transport over loopback, and a node still busy with
earlier samples or waiting for the GIL), then the node's stages until the prediction was
published (:data:`hapticguide.serving.serve.STAGES`: DDS take, CDR decoding, depth
decoding and downsampling, live sync, VAE encoding, the predictor with its network,
building and writing the messages), the batch's earlier samples included. They add up to
the latency.

Figures per variant and plan: predictions timed, p50 and p99 and max in ms, the share
over the target, and the mean of each part over all predictions and over the slowest 1 %.
Other processes on the same cores lengthen the tail: the provenance has the 1-minute load
before and after (``bench/results_file.py``). Target (issue 26): p99 under 10 ms. A run
that times no prediction exits non-zero and writes nothing.
"""

from __future__ import annotations

import os
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scratch
from results_file import bench_parser, nothing_measured, parse, positive_int, write_results

from hapticguide import registry
from hapticguide.config import Params, load_params
from hapticguide.serving.dds import LOOPBACK_CONFIG, Bus
from hapticguide.serving.play import run_play
from hapticguide.serving.replay import load_predictor, replay, synced_ticks, ticks_of
from hapticguide.serving.serve import PLANS, Answer, LiveServer
from hapticguide.sim.simulate import simulate_session

MODALITIES = ("R", "RD")
TARGET_P99_MS = 10.0
#: a DDS domain of its own, on the loopback configuration: fixed per process, so that
#: runs at the same time (tests, other checkouts) do not hear each other (tests: 100-199)
DOMAIN = 200 + os.getpid() % 30
#: no status line during a run
NO_STATUS_S = 1e9
#: the smoke session: long enough for ticks predicted with a recorded future before its end
SMOKE_SESSION_S, SMOKE_RATE = (10.0, 10.0), 8.0
#: enough for one prediction (8 observed, 12 predicted ticks)
WARMUP_TICKS = 24


def serve_latency(params: Params, session: Path, model: Path, vae: Path | None, plan: str,
                  rate: float) -> tuple[list[dict[str, float]], float]:
    """Play ``session`` into a fresh node of ``model``: per prediction, its latency and
    where it went (:func:`latency_parts`, ms), and how far the player fell behind its
    schedule (s).

    A replay of the session's first ticks beforehand compiles or loads the network's
    kernel, which the first prediction of a process would otherwise pay."""
    replay(load_predictor(model, vae, params.ingest), ticks_of(synced_ticks(
        session, params.ingest)[1])[:WARMUP_TICKS])
    server = LiveServer(load_predictor(model, vae, params.ingest), params.ingest,
                        Bus(DOMAIN), plan=plan)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve_until, args=(stop, NO_STATUS_S))
    thread.start()
    written: dict[tuple[str, int], int] = {}
    try:
        mapped = [t for t in server.ingest.topics.model_dump().values() if t]
        played = run_play(session, rate=rate, topics=mapped, wait_s=30.0, domain_id=DOMAIN,
                          written=written)
    finally:
        stop.set()
        thread.join(60)
    if sorted(played["matched"]) != sorted(mapped):
        nothing_measured(f"the node's readers did not match the player's writers: "
                         f"{played['matched']} of {mapped}")
    return ([latency_parts(a, written[a.topic, a.source_ns]) for a in server.answered],
            played["max_behind_s"])


def latency_parts(answer: Answer, written_ns: int) -> dict[str, float]:
    """One prediction's latency and its parts (ms): from the write of the sample that
    completed the tick to the node waking up with it (DDS delivery, and the node busy
    with earlier samples or waiting for the player's turn of the GIL), then the node's
    stages (:data:`~hapticguide.serving.serve.STAGES`) until it was published."""
    return {"latency": (answer.done_ns - written_ns) / 1e6,
            "delivery_and_wait": (answer.woke_ns - written_ns) / 1e6,
            **{stage: ns / 1e6 for stage, ns in answer.stages_ns.items()}}


def latency_figures(runs: list[tuple[list[dict[str, float]], float]], what: str) -> dict:
    """p50, p99, max and the share over the target of the latencies of ``runs``, and the
    mean of each part over all predictions and over the slowest 1 % (the tail)."""
    parts = [p for predictions, _ in runs for p in predictions]
    if not parts:
        nothing_measured(f"no prediction timed for {what}")
    table = {k: np.array([p[k] for p in parts]) for k in parts[0]}
    ms = table.pop("latency")
    tail = ms >= np.percentile(ms, 99)
    return {"predictions_timed": int(ms.size),
            "p50_ms": round(float(np.percentile(ms, 50)), 3),
            "p99_ms": round(float(np.percentile(ms, 99)), 3),
            "max_ms": round(float(ms.max()), 3),
            "share_over_target": round(float((ms > TARGET_P99_MS).mean()), 4),
            "player_max_behind_s": max(behind for _, behind in runs),
            "parts_mean_ms": {k: round(float(v.mean()), 3) for k, v in table.items()},
            "parts_mean_ms_slowest_1pct": {k: round(float(v[tail].mean()), 3)
                                           for k, v in table.items()}}


def bench_models(params: Params, root: Path, smoke: bool) -> tuple[Params, dict[str, tuple]]:
    """Untrained R and R+D checkpoints (and the VAE) of fold 0: modality -> (gru, vae)."""
    hidden = params.train.hidden
    ws = scratch.tiny_workspace(params, root / "workspace")
    if not smoke:  # the stage's network size, not the tiny workspace's
        ws = ws.model_copy(update={"train": ws.train.model_copy(update={"hidden": hidden})})
    seed = ws.train.seed_list[0]
    vae = scratch.random_vae(ws, "seen", 0, full_size=True)
    return ws, {m: (scratch.random_gru(ws, "seen", m, 0, seed),
                    vae if registry.variant(m).frames else None) for m in MODALITIES}


def main(argv: Sequence[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--rate", type=float, default=2.0,
                    help="playback speed-up (default: 2, twice the robot's message rate)")
    ap.add_argument("--sessions", type=positive_int, default=3,
                    help="simulated sessions played per variant and plan (default: 3)")
    args = parse(ap, argv, "serve")
    params = load_params(args.params)
    os.environ["CYCLONEDDS_URI"] = LOOPBACK_CONFIG  # never the network, whatever is set
    with tempfile.TemporaryDirectory(prefix="bench_serve-") as tmp_s:
        tmp = Path(tmp_s)
        duration = SMOKE_SESSION_S if args.smoke else params.sim.duration_s
        rate = SMOKE_RATE if args.smoke else args.rate
        n = 1 if args.smoke else args.sessions
        sim = scratch.sim_profile(params, tmp, duration_s=duration)
        sessions = [Path(simulate_session(sim, "p01", i, i).path) for i in range(n)]
        ws, models = bench_models(params, tmp, args.smoke)
        variants = {registry.label(m): {plan: latency_figures(
            [serve_latency(ws, f, gru, vae, plan, rate) for f in sessions],
            f"{registry.label(m)} ({plan})") for plan in PLANS}
            for m, (gru, vae) in models.items()}
    figures = {"threads": 1, "rate": rate, "sessions": n, "session_s": duration,
               "hidden": ws.train.hidden, "variants": variants, "target_p99_ms": TARGET_P99_MS}
    write_results(figures, args, ws.model_copy(update={"sim": sim.sim}),
                  ("sim", "ingest", "train", "vae"), threads=(1,))


if __name__ == "__main__":
    main()
