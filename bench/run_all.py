"""Rerun every benchmark, one process at a time, and write the README's table of figures.

Usage (from the repository root, the virtual environment active):

* ``python bench/run_all.py``: every benchmark at full size (after ``dvc repro``: three of
  them read its outputs), each writing its file in ``bench/results/``, then the table;
* ``python bench/run_all.py --smoke``: every script's smoke mode (a few seconds each,
  figures in a temporary folder, no table): checks that they all run;
* ``python bench/run_all.py --only serve,train``: those benchmarks (names as in
  :data:`BENCHES`), then the table;
* ``python bench/run_all.py --table``: no benchmark, only the table.

Why one process each and one at a time: the scripts set thread counts, tracking URIs and
worker pools for their whole process, and two at once would each time the other's load.
A failing benchmark does not stop the others; the command exits non-zero if any failed.

The table (between :data:`START` and :data:`END` in the README's "Benchmarks" section) is
written from the results files alone: a few headline figures of each (:data:`HEADLINES`)
and its provenance (``bench/results_file.py``): commit, CPU, torch threads and the sgemm
on them, the 1-minute load before and after, and the run's wall time. A file without
provenance (written before it was recorded) is listed as such, to be rerun.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
RESULTS_DIR = BENCH / "results"
README = ROOT / "README.md"
START = ("<!-- bench-table: written by `python bench/run_all.py --table` from "
         "bench/results/*.json; edits here are overwritten -->")
END = "<!-- /bench-table -->"


@dataclass(frozen=True)
class Bench:
    """One benchmark run: its name, script, own options and results file."""

    name: str
    script: str
    options: tuple[str, ...] = ()

    @property
    def results(self) -> str:
        return f"{self.name}.json"


#: every run, in the order the README lists them (``batch_variants``: the same script
#: on every variant at the two closest settings of ``batch``)
BENCHES = (
    Bench("simulate", "bench_simulate.py"),
    Bench("sync", "bench_sync.py"),
    Bench("train", "bench_train.py"),
    Bench("batch", "bench_batch.py"),
    Bench("batch_variants", "bench_batch.py",
          ("--variants", "all", "--grid", "32:0.003,64:0.005")),
    Bench("vae", "bench_vae.py"),
    Bench("depth_visibility", "bench_depth_visibility.py"),
    Bench("predict", "bench_predict.py"),
    Bench("serve", "bench_serve.py"),
    Bench("adapt", "bench_adapt.py"),
)


def command(bench: Bench, params: str, out: Path, smoke: bool) -> list[str]:
    """The command line of one run (a smoke run without the benchmark's own options:
    its smoke sizes are fixed)."""
    extra = ("--smoke",) if smoke else bench.options
    return [sys.executable, str(BENCH / bench.script), "--params", params, "--out", str(out),
            *extra]


def run_env(smoke: bool, guard_dir: Path) -> dict[str, str]:
    """The environment of a run. Smoke runs: one numba thread (their figures mean nothing,
    and compiled loops' OpenMP threads stall for seconds on busy cores) and an MLflow
    store in ``guard_dir``, so that none can touch the project's."""
    env = {**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true"}
    if smoke:
        env |= {"NUMBA_NUM_THREADS": "1",
                "MLFLOW_TRACKING_URI": f"sqlite:///{guard_dir}/guard.db"}
    return env


def run_bench(bench: Bench, params: str, out: Path, smoke: bool,
              timeout_s: float | None = None) -> subprocess.CompletedProcess:
    """Run one benchmark from the repository root; its output captured."""
    out.parent.mkdir(parents=True, exist_ok=True)
    return subprocess.run(command(bench, params, out, smoke), cwd=ROOT,
                          env=run_env(smoke, out.parent), capture_output=True, text=True,
                          timeout=timeout_s)


# --- the table ---------------------------------------------------------------------------


def at(figures: dict[str, Any], path: str) -> Any:
    """The value at dotted ``path``."""
    node: Any = figures
    for key in path.split("."):
        node = node[key]
    return node


def _simulate(f: dict) -> str:
    return (f"{f['depth_frames_per_s_one_core']} depth frames/s on one core; "
            f"{f['sessions_per_minute']} sessions/min on {f['workers']} workers; default "
            f"profile {f['default_profile']['projected_wall_s']} s projected "
            f"(target {f['default_profile']['target_wall_s']} s)")


def _sync(f: dict) -> str:
    one, memory = f["sync_1_worker"], f["memory_10min_session"]
    return (f"{one['mb_per_s']} MB/s, {one['share_of_raw_rate']:.0%} of a plain read "
            f"(target {one['target_share']:.0%}); 2 workers x{f['sync_2_workers']['speedup']}"
            + (f"; 10-min session {memory['peak_rss_mib']} MiB" if memory else ""))


def _train(f: dict) -> str:
    batch = f["batch_size"]
    stacks = [f"{p} M{m}: {at(f, f'training.stacked.M{m}_batch{batch}.model_windows_per_s'):.0f}"
              for p, m in f["stage_stack_sizes"].items()]
    kernel = f["inference_batch1_one_thread"]["numba_kernel_serving_path"]
    return (f"model-windows/s at batch {f['batch_size']}, {'; '.join(stacks)}; kernel "
            f"{kernel['median_us']} µs per window; start-up {f['stage_startup_s']} s; paper "
            f"profile {f['paper_profile_projection']['gru_training_hours']} h projected")


def _batch(f: dict) -> str:
    settings: dict[tuple[int, float], list[dict]] = {}
    for r in f["runs"]:
        settings.setdefault((r["batch_size"], r["lr"]), []).append(r)
    return "; ".join(f"batch {b} lr {lr}: {sum(r['stage_seconds'] for r in rs):.0f} s, val "
                     f"loss {sum(r['mean_best_val_loss'] for r in rs) / len(rs):.5f}"
                     for (b, lr), rs in settings.items()) + f" ({len(f['runs'])} stages)"


def _vae(f: dict) -> str:
    return (f"NHWC {min(f['nhwc']['ms_per_step'])} ms/step, {f['nhwc']['frames_per_s']} "
            f"frames/s, x{f['nhwc_speedup']} NCHW, {f['nhwc']['share_of_sgemm']:.0%} of sgemm")


def _depth_visibility(f: dict) -> str:
    w, h = f["chosen_depth_size"]
    size = f["sizes"][f"{w}x{h}"]
    epoch = next(v for k, v in size.items() if k.startswith("vae_epoch_s"))
    return (f"{w}x{h}: {size['foot_cells_per_frame']} foot cells/frame, a foot in "
            f"{size['frames_with_a_foot_cell']:.0%} of frames; VAE epoch {epoch} s")


def _predict(f: dict) -> str:
    return "µs per tick (median / p99): " + "; ".join(
        f"{v} {x['median_us']:.0f} / {x['p99_us']:.0f}" for v, x in f["variants"].items()
        if "skipped" not in x)


def _serve(f: dict) -> str:
    return "ms (p50 / p99): " + "; ".join(
        f"{v} {plan} {x['p50_ms']:.1f} / {x['p99_ms']:.1f}"
        for v, plans in f["variants"].items() for plan, x in plans.items()) + \
        f" (target p99 {f['target_p99_ms']:g})"


def _adapt(f: dict) -> str:
    return (f"median {f['median_s']:.2f} s, max {f['max_s']:.2f} s (target {f['target_s']:g} "
            f"s); adopted {f['adopted_share']:.0%}")


#: per results file, its headline figures as one line
HEADLINES: dict[str, Callable[[dict], str]] = {
    "simulate": _simulate, "sync": _sync, "train": _train, "batch": _batch,
    "batch_variants": _batch, "vae": _vae, "depth_visibility": _depth_visibility,
    "predict": _predict, "serve": _serve, "adapt": _adapt,
}


def _measured(p: dict) -> tuple[str, str, str]:
    """Commit, machine and load columns of a provenance record."""
    git = p["git"]
    commit = (git["commit"] or "?")[:7] + (" (dirty)" if git.get("dirty") else "")
    sgemm = ", ".join(f"{g} GFLOP/s on {t}" for t, g in p["sgemm_1024_gflops"].items())
    load = p["load_1min"]
    return (f"`{commit}` {p['finished_utc'][:10]}",
            f"{p['cpu_model']}, {p['cpu_count']} CPUs; sgemm {sgemm}",
            f"{load['before']:g} → {load['after']:g}")


def table(results_dir: Path) -> str:
    """The Markdown table of every results file in ``results_dir`` (module docstring)."""
    rows = ["| results | headline figures | commit, date | machine | 1-min load | wall |",
            "| --- | --- | --- | --- | --- | --- |"]
    for bench in BENCHES:
        path = results_dir / bench.results
        if not path.is_file():
            continue
        figures = json.loads(path.read_text())
        try:
            headline = HEADLINES[bench.name](figures)
        except (KeyError, TypeError, StopIteration):
            headline = "(an older format: rerun)"
        p = figures.get("provenance")
        cells = (*_measured(p), f"{p['wall_s']:.0f} s") if p else \
            ("no provenance: rerun", "", "", "")
        rows.append(f"| `{bench.results}` | {headline} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def write_table(readme: Path, results_dir: Path) -> None:
    """Replace what lies between :data:`START` and :data:`END` in ``readme`` with
    :func:`table`; the rest of the file is left as it is."""
    text = readme.read_text()
    if text.count(START) != 1 or text.count(END) != 1 or text.index(START) > text.index(END):
        raise SystemExit(f"{readme}: needs one {START!r} line and one {END!r} after it")
    head, rest = text.split(START)
    _, tail = rest.split(END)
    readme.write_text(f"{head}{START}\n{table(results_dir)}\n{END}{tail}")


# --- the command -------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--params", default="params.yaml")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--smoke", action="store_true",
                      help="every script's smoke mode, figures in a temporary folder")
    mode.add_argument("--table", action="store_true",
                      help="only rewrite the README's table from bench/results/*.json")
    ap.add_argument("--only", type=lambda s: s.split(","), default=None,
                    help="comma-separated names: " + ",".join(b.name for b in BENCHES))
    args = ap.parse_args(argv)
    names = [b.name for b in BENCHES]
    unknown = sorted(set(args.only or ()) - set(names))
    if unknown:
        ap.error(f"unknown benchmarks {unknown}; known: {names}")
    chosen = [b for b in BENCHES if args.only is None or b.name in args.only]
    if args.smoke:  # each script once: a smoke run ignores a benchmark's own options
        chosen = [b for i, b in enumerate(chosen)
                  if b.script not in {c.script for c in chosen[:i]}]
    failed = []
    path = Path(args.params).resolve()  # the runs start in the repository root
    params = str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)
    if not args.table:
        out_dir = Path(tempfile.mkdtemp(prefix="bench-smoke-")) if args.smoke else RESULTS_DIR
        for bench in chosen:
            start = time.monotonic()
            run = run_bench(bench, params, out_dir / bench.results, args.smoke)
            seconds = time.monotonic() - start
            print(f"{bench.name}: {'ok' if run.returncode == 0 else 'FAILED'} in "
                  f"{seconds:.0f} s -> {out_dir / bench.results}", flush=True)
            if run.returncode:
                failed.append(bench.name)
                print(run.stdout[-2000:] + run.stderr[-3000:], file=sys.stderr)
    if not args.smoke:
        write_table(README, RESULTS_DIR)
        print(f"table written to {README}")
    if failed:
        raise SystemExit(f"failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
