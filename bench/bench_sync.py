"""Benchmark the sync stage against a plain ``mcap`` read of the same files.

Usage: ``python bench/bench_sync.py [--files N] [--out bench/results/sync.json]``;
``--smoke``: two simulated 6 s sessions, one repeat, the memory figure on an 8 s session.

Figures (written to the results file), all on this machine in one run:
* raw read: the plain ``mcap`` reader iterating every message of N simulated sessions
  (decompressed, not decoded), MB/s of file and messages/s, one process;
* sync, one worker: the same files through :func:`sync_file` (decode, resample, depth
  downsampling, Parquet write), MB/s and depth frames/s, and its share of the raw rate;
* sync, two workers: :func:`run_sync` on the same files, and its speed-up over one worker;
* peak memory (max RSS) of one worker syncing a 10-minute session, in a fresh process.
Targets (issue 3): >= 70 % of the raw read rate per core, >= 1.7x on 2 workers, < 1 GiB.
Each timing is the best of ``--repeats`` runs, to damp noise from other processes; the raw
read and the one-worker sync take turns within each repeat, so that a slow spell of other
processes on the machine hits both alike rather than only the one whose turn it is.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import scratch
from mcap.reader import make_reader
from results_file import bench_parser, parse, positive_int, write_results

from hapticguide.config import Params, load_params
from hapticguide.data.ingest.sync import sync_file
from hapticguide.pipeline.sync import run_sync
from hapticguide.sim.simulate import simulate_session

LONG_SESSION_S, SMOKE_LONG_SESSION_S = 600.0, 8.0


def _best(fns: list[Callable[[], object]], repeats: int) -> list[float]:
    """Best wall time of each of ``fns`` over ``repeats`` rounds, each round running all."""
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def raw_read(files: list[Path]) -> int:
    """Messages in ``files``, read with the plain ``mcap`` reader (not decoded)."""
    n = 0
    for f in files:
        with f.open("rb") as fh:
            for _ in make_reader(fh).iter_messages(log_time_order=False):
                n += 1
    return n


def sample_files(params: Params, n: int, tmp: Path) -> list[Path]:
    """N sessions of the default profile: from data/raw/sim if present, else simulated."""
    have = sorted(Path(params.sim.out_dir).glob("*/*.mcap"))
    if len(have) >= n:
        return have[:n]
    sim = params.sim.model_copy(update={"out_dir": str(tmp / "raw")})
    p = params.model_copy(update={"sim": sim})
    per = len(params.sim.participants)
    return [Path(simulate_session(p, params.sim.participants[i % per], i // per, i).path)
            for i in range(n)]


def long_session(params: Params, tmp: Path, seconds: float) -> Path:
    """One simulated session of ``seconds``."""
    sim = params.sim.model_copy(update={"out_dir": str(tmp / "long"),
                                        "duration_s": (seconds, seconds)})
    return Path(simulate_session(params.model_copy(update={"sim": sim}), "p01", 0, 0).path)


def peak_rss_mib(path: Path, params_file: str, out_dir: Path) -> float:
    """Max RSS of a fresh process that syncs ``path`` (includes interpreter and imports)."""
    code = (
        "import sys, resource; from pathlib import Path;"
        "from hapticguide.config import load_params;"
        "from hapticguide.data.ingest.sync import sync_file;"
        f"p = load_params({params_file!r}).ingest;"
        f"p = p.model_copy(update={{'out_dir': {str(out_dir)!r}}});"
        f"e = sync_file(Path({str(path)!r}), Path({str(path.parent)!r}), p);"
        "assert e['status'] == 'ok', e;"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True, env={**os.environ})
    return int(out.stdout.strip().splitlines()[-1]) / 1024


def main(argv: Sequence[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--files", type=positive_int, default=12)
    ap.add_argument("--repeats", type=positive_int, default=3)
    ap.add_argument("--skip-memory", action="store_true", help="skip the 10-minute session")
    args = parse(ap, argv, "sync")
    params = load_params(args.params)
    long_s = LONG_SESSION_S
    with tempfile.TemporaryDirectory(prefix="bench_sync-") as tmp_s:
        tmp = Path(tmp_s)
        if args.smoke:  # simulated here, never the workspace's data/raw/sim
            params = scratch.sim_profile(params, tmp, duration_s=scratch.SMOKE_SESSION_S)
            args.files, args.repeats, long_s = 2, 1, SMOKE_LONG_SESSION_S
        files = sample_files(params, args.files, tmp)
        mb = sum(f.stat().st_size for f in files) / 1e6
        messages = raw_read(files)
        ing = params.ingest.model_copy(update={"out_dir": str(tmp / "synced"),
                                               "report": str(tmp / "sync.json")})
        frames = 0

        def sync_one() -> None:
            nonlocal frames
            frames = sum(sync_file(f, f.parent.parent, ing)["depth"]["frames"] for f in files)

        sync_one()  # warm-up, as ``raw_read`` above: imports, page cache
        t_raw, t_one = _best([lambda: raw_read(files), sync_one], args.repeats)
        raw_dir = tmp / "linked"
        for f in files:
            (raw_dir / f.parent.name).mkdir(parents=True, exist_ok=True)
            (raw_dir / f.parent.name / f.name).symlink_to(f.resolve())
        two = ing.model_copy(update={"raw_dir": str(raw_dir), "workers": 2})
        (t_two,) = _best([lambda: run_sync(two, progress=False)], args.repeats)
        memory = None
        if not args.skip_memory:
            long = long_session(params, tmp, long_s)
            memory = {"session_s": long_s,
                      "file_mib": round(long.stat().st_size / 2**20, 1),
                      "peak_rss_mib": round(peak_rss_mib(long, args.params, tmp / "m"), 1),
                      "target_mib": 1024}
    figures = {
        "files": len(files), "file_mb": round(mb, 1), "messages": messages,
        "depth_frames": frames,
        "raw_read": {"s": round(t_raw, 3), "mb_per_s": round(mb / t_raw, 1),
                     "messages_per_s": round(messages / t_raw)},
        "sync_1_worker": {"s": round(t_one, 3), "mb_per_s": round(mb / t_one, 1),
                          "depth_frames_per_s": round(frames / t_one, 1),
                          "share_of_raw_rate": round(t_raw / t_one, 3), "target_share": 0.7},
        "sync_2_workers": {"s": round(t_two, 3), "speedup": round(t_one / t_two, 2),
                           "target_speedup": 1.7},
        "memory_10min_session": memory,
        "parent_peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
    }
    write_results(figures, args, params, ("sim", "ingest"), threads=(1,))


if __name__ == "__main__":
    main()
