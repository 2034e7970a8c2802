"""Shared by the benchmark scripts: their command line, and the rules for their results file.

Every script takes ``--params``, ``--out`` and ``--smoke``. ``--smoke`` runs the same code
on tiny sizes in a few seconds (``tests/test_bench.py`` runs each one so that a script
cannot rot unnoticed); its figures are marked ``"smoke": true`` and never go to
``bench/results/``, where the committed figures of full runs live: without ``--out`` they
go to a temporary folder.

A script that measured nothing (every case skipped, an input missing) calls
:func:`nothing_measured`: it exits non-zero with the reason and writes no file, so a
results file full of "skipped" can never pass for a run.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

RESULTS_DIR = Path(__file__).resolve().parent / "results"
#: where ``--smoke`` writes without ``--out``
SMOKE_DIR = Path(tempfile.gettempdir()) / "hapticguide-bench-smoke"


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
    if args.out is None:
        args.out = (SMOKE_DIR if args.smoke else RESULTS_DIR) / f"{name}.json"
    if args.smoke and args.out.resolve().is_relative_to(RESULTS_DIR):
        ap.error(f"--smoke figures must not go to {RESULTS_DIR} (give --out elsewhere)")
    return args


def write_results(figures: dict[str, Any], out: str | Path, smoke: bool = False) -> None:
    """Write ``figures`` to ``out`` (folders created) and echo them; smoke runs say so."""
    if smoke:
        figures = {"smoke": True, **figures}
    path = Path(out)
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
