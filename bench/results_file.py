"""Shared by the benchmark scripts: their command line, and the rules for their results file.

Every script takes ``--params``, ``--out`` and ``--smoke``. ``--smoke`` runs the same code
on tiny sizes in a few seconds (``tests/test_bench.py`` runs each one so that a script
cannot rot unnoticed); its figures are marked ``"smoke": true`` and never go to
``bench/results/``, where the committed figures of full runs live: without ``--out`` they
go to a temporary folder.

A script that measured nothing (every case skipped, an input missing) calls
:func:`nothing_measured`: it exits non-zero with the reason and writes no file, so a
results file full of "skipped" can never pass for a run.

Every results file carries its ``provenance`` (:func:`provenance`, added by
:func:`write_results`): figures from a machine that was busy, a dirty tree or other
parameters are otherwise indistinguishable from the ones they are compared with. It is
the git commit and whether tracked files other than ``bench/results/`` differed from it,
the parameters file's SHA-256 and the sections the script read (as it used them, overrides
included), the CPU model, the torch thread counts the script ran with and a 1024^3 float32
sgemm on each (the machine's speed at that moment, :func:`sgemm_gflops`), the 1-minute
load average when the script parsed its command line and when it wrote its results, the
command and its wall time.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, NoReturn

import torch

from hapticguide.config import Params

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = Path(__file__).resolve().parent / "results"
#: where ``--smoke`` writes without ``--out``
SMOKE_DIR = Path(tempfile.gettempdir()) / "hapticguide-bench-smoke"
#: sgemm repetitions timed for the provenance (smoke runs: a quick look)
SGEMM_REPS, SMOKE_SGEMM_REPS = 10, 2


def bench_parser(doc: str) -> argparse.ArgumentParser:
    """The options every benchmark has; its own are added by the caller."""
    ap = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--out", type=Path, default=None,
                    help="results file (default: bench/results/<name>.json; with --smoke a "
                         f"file in {SMOKE_DIR})")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny sizes, a few seconds, inputs built in a temporary folder: "
                         "checks that the script runs, its figures mean nothing")
    return ap


def positive_int(text: str) -> int:
    """An ``argparse`` type: a count of at least 1 (0 would measure nothing)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text}: must be at least 1")
    return value


def parse(ap: argparse.ArgumentParser, argv: Sequence[str] | None,
          name: str) -> argparse.Namespace:
    """``ap.parse_args(argv)`` with ``out`` resolved to ``<name>.json`` in its folder.

    Smoke figures are refused a path under ``bench/results/``: they would overwrite the
    committed figures of a full run with meaningless ones."""
    args = ap.parse_args(argv)
    args.started = (time.monotonic(), os.getloadavg()[0])  # for the provenance
    if args.out is None:
        args.out = (SMOKE_DIR if args.smoke else RESULTS_DIR) / f"{name}.json"
    if args.smoke and args.out.resolve().is_relative_to(RESULTS_DIR):
        ap.error(f"--smoke figures must not go to {RESULTS_DIR} (give --out elsewhere)")
    return args


def sgemm_gflops(threads: int, reps: int = SGEMM_REPS, n: int = 1024) -> float:
    """GFLOP/s of an ``n``^3 float32 matrix product on ``threads`` torch threads (after one
    untimed product); torch's thread count is restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        a, b = torch.randn(n, n), torch.randn(n, n)
        a @ b
        t = time.perf_counter()
        for _ in range(reps):
            a @ b
        return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9
    finally:
        torch.set_num_threads(before)


def _git() -> dict[str, Any]:
    """The commit, and the tracked files that differ from it (``bench/results/`` aside:
    the results files a run of every benchmark writes as it goes)."""
    def git(*cmd: str) -> str:
        return subprocess.run(["git", "-C", str(REPO), *cmd], capture_output=True, text=True,
                              check=True).stdout

    try:
        changed = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no",
                                            "--", ".", ":(exclude)bench/results").splitlines()]
        return {"commit": git("rev-parse", "HEAD").strip(), "dirty": bool(changed),
                "changed": changed}
    except (OSError, subprocess.CalledProcessError) as err:
        return {"commit": None, "error": str(err)}


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(args: argparse.Namespace, params: Params, sections: Sequence[str],
               threads: Sequence[int]) -> dict[str, Any]:
    """Where and how a run measured (module docstring); ``args`` from :func:`parse`,
    ``params`` as the script used them, ``sections`` it read, ``threads``: the torch
    thread counts it measured with."""
    started, load_before = args.started
    load_after = os.getloadavg()[0]  # before the sgemm adds its own load
    reps = SMOKE_SGEMM_REPS if args.smoke else SGEMM_REPS
    dump = params.model_dump(mode="json")
    return {
        "git": _git(),
        "params": {"file": str(args.params),
                   "sha256": hashlib.sha256(Path(args.params).read_bytes()).hexdigest(),
                   "sections": {name: dump[name] for name in sections}},
        "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
        "platform": platform.platform(), "python": platform.python_version(),
        "torch": torch.__version__, "torch_threads": sorted(set(threads)),
        "load_1min": {"before": round(load_before, 2), "after": round(load_after, 2)},
        "sgemm_1024_gflops": {str(t): round(sgemm_gflops(t, reps), 1)
                              for t in sorted(set(threads))},
        "command": [Path(sys.argv[0]).name, *sys.argv[1:]],
        "wall_s": round(time.monotonic() - started, 1),
        "finished_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def write_results(figures: dict[str, Any], args: argparse.Namespace, params: Params,
                  sections: Sequence[str], threads: Sequence[int]) -> None:
    """Write ``figures`` and their :func:`provenance` to ``args.out`` (folders created)
    and echo them; smoke runs say so."""
    figures = {**({"smoke": True} if args.smoke else {}), **figures,
               "provenance": provenance(args, params, sections, threads)}
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps(figures, indent=2))


def nothing_measured(reason: str) -> NoReturn:
    """Exit with status 1 and ``reason`` on stderr, writing no results file."""
    script = Path(sys.argv[0]).name or "benchmark"
    raise SystemExit(f"{script}: measured nothing, no results written: {reason}")


def require_inputs(paths: dict[str, Path], hint: str) -> None:
    """:func:`nothing_measured` unless every path exists (``paths``: what -> where)."""
    missing = [f"{what} ({path})" for what, path in paths.items() if not Path(path).exists()]
    if missing:
        nothing_measured(f"missing {', '.join(missing)}: {hint}")
