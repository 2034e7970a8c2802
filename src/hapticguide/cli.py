"""``hapticguide`` command line: ad-hoc access to the same functions the DVC stages call."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hapticguide.config import ParamsError, load_params, parse_params
from hapticguide.ingest.streams import IngestError


def _simulate(args: argparse.Namespace) -> int:
    from hapticguide.sim.simulate import run_simulation

    params = load_params(args.params)
    overrides = {k: v for k, v in (("out_dir", args.out_dir),
                                   ("sessions_per_participant", args.sessions),
                                   ("workers", args.workers)) if v is not None}
    if overrides:  # validated like the file itself, before anything is deleted or written
        data = params.model_dump(mode="json")
        data["sim"].update(overrides)
        params = parse_params(data, f"{args.params} with command-line overrides")
    results = run_simulation(params, progress=not args.quiet)
    size = sum(r.bytes for r in results) / 2**20
    print(f"wrote {len(results)} sessions ({size:.1f} MiB) under {params.sim.out_dir}; "
          f"calibration: {params.calibration.report_md}")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from hapticguide.ingest.inspect import inspect_file

    params = load_params(args.params)
    for f in args.files:
        print(inspect_file(Path(f), params.ingest.topics))
    return 0


def _sync(args: argparse.Namespace) -> int:
    from hapticguide.ingest.sync import SyncError, run_sync

    params = load_params(args.params)
    overrides = {k: v for k, v in (("raw_dir", args.raw_dir), ("out_dir", args.out_dir),
                                   ("report", args.report), ("on_error", args.on_error))
                 if v is not None}
    if overrides:
        data = params.model_dump(mode="json")
        data["ingest"].update(overrides)
        params = parse_params(data, f"{args.params} with command-line overrides")
    try:
        report = run_sync(params.ingest, progress=not args.quiet)
    except SyncError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"{report['files']} files: {report['ok']} ok, {report['salvaged']} salvaged, "
          f"{report['skipped']} skipped; {report['ticks']} ticks -> {params.ingest.out_dir}; "
          f"report: {params.ingest.report}")
    return 0


def _windows(args: argparse.Namespace) -> int:
    from hapticguide.windows import run_windows_stage

    result = run_windows_stage(load_params(args.params))
    print(f"{result['windows']['total_windows']} windows, "
          f"{len(result['normalizers'])} fold normalizers")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hapticguide", description=__doc__)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="parameter file (default: params.yaml)")
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="generate simulated MCAP sessions (params: sim)")
    sim.add_argument("--out-dir", help="override sim.out_dir")
    sim.add_argument("--sessions", type=int, help="override sim.sessions_per_participant")
    sim.add_argument("--workers", type=int, help="override sim.workers")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=_simulate)
    syn = sub.add_parser("sync", help="MCAP sessions -> 4 Hz synced Parquet (params: ingest)")
    syn.add_argument("raw_dir", nargs="?", help="override ingest.raw_dir")
    syn.add_argument("out_dir", nargs="?", help="override ingest.out_dir")
    syn.add_argument("--report", help="override ingest.report")
    syn.add_argument("--on-error", choices=["fail", "skip"], help="override ingest.on_error")
    syn.add_argument("--quiet", action="store_true", help="no progress bar")
    syn.set_defaults(func=_sync)
    win = sub.add_parser("windows", help="synced sessions -> 20-tick window shards, folds, "
                                         "normalizers (params: windows, folds)")
    win.set_defaults(func=_windows)
    ins = sub.add_parser("inspect", help="streams of MCAP files and what the topic map makes "
                                         "of them (params: ingest.topics)")
    ins.add_argument("files", nargs="+", help="MCAP files")
    ins.set_defaults(func=_inspect)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ParamsError, IngestError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
