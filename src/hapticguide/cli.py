"""``hapticguide`` command line: ad-hoc access to the same functions the DVC stages call."""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import sys
from pathlib import Path

from hapticguide import registry
from hapticguide.config import Params, load_params, parse_params


def _load(path: Path, section: str, **overrides: object) -> Params:
    """``params.yaml`` with the given command-line values (``None``: not given) in one section.

    The overrides are validated like the file itself, before a stage deletes or writes
    anything.
    """
    params = load_params(path)
    given = {k: v for k, v in overrides.items() if v is not None}
    if not given:
        return params
    data = params.model_dump(mode="json")
    data[section].update(given)
    return parse_params(data, f"{path} with command-line overrides")


def _simulate(args: argparse.Namespace) -> int:
    from hapticguide.sim.simulate import run_simulation

    params = _load(args.params, "sim", out_dir=args.out_dir,
                   sessions_per_participant=args.sessions, workers=args.workers)
    results = run_simulation(params, progress=not args.quiet)
    size = sum(r.bytes for r in results) / 2**20
    print(f"wrote {len(results)} sessions ({size:.1f} MiB) under {params.sim.out_dir}; "
          f"their truth: {params.calibration.truth_file}")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from hapticguide.sim.calibration import run_calibration

    params = load_params(args.params)
    overall = run_calibration(params)["overall"]
    failed = [k for k, ok in overall["meets"].items() if not ok]
    print(f"{overall['sessions']} sessions: delayed-robot n {overall['best_n']}, speed "
          f"{overall['speed_m_s']:.2f} m/s, sway {overall['sway_pp_m'] * 100:.1f} cm, "
          f"intrinsic spread {overall['intrinsic_spread_m'] * 100:.1f} cm; targets missed: "
          f"{', '.join(failed) or 'none'}; figures: {params.calibration.report_json}")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from hapticguide.data.ingest.inspect import inspect_file

    params = load_params(args.params)
    for f in args.files:
        print(inspect_file(Path(f), params.ingest.topics))
    return 0


def _sync(args: argparse.Namespace) -> int:
    from hapticguide.pipeline.sync import SyncError, run_sync

    params = _load(args.params, "ingest", raw_dir=args.raw_dir, out_dir=args.out_dir,
                   report=args.report, on_error=args.on_error)
    try:
        report = run_sync(params.ingest, progress=not args.quiet)
    except SyncError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"{report['files']} files: {report['ok']} ok, {report['salvaged']} salvaged, "
          f"{report['skipped']} skipped; {report['ticks']} ticks -> {params.ingest.out_dir}; "
          f"report: {params.ingest.report}")
    if report["ticks_without_depth"]:
        print(f"warning: {report['ticks_without_depth']} of {report['ticks']} ticks have no depth "
              f"frame at most ingest.depth_tolerance_s = {params.ingest.depth_tolerance_s} s old "
              f"(null depth: a window that observes such a tick has no {registry.DEPTH.letter}); "
              "a free-running camera needs a tolerance of at least one frame period",
              file=sys.stderr)
    return 0


def _windows(args: argparse.Namespace) -> int:
    from hapticguide.pipeline.windows import run_windows_stage

    result = run_windows_stage(load_params(args.params))
    print(f"{result['windows']['total_windows']} windows, "
          f"{len(result['normalizers'])} fold normalizers")
    return 0


#: per-protocol stages: command -> (module, function taking (params, protocol), help)
PROTOCOL_STAGES = {
    "vae": ("hapticguide.pipeline.depth_latents", "run_vae_stage",
            "train the depth VAE of every fold of a protocol (params: vae)"),
    "latents": ("hapticguide.pipeline.depth_latents", "run_latents_stage",
                "encode all depth frames with each fold's VAE"),
    "baselines": ("hapticguide.pipeline.baselines", "run_baselines",
                  "baseline predictions for every fold (params: baselines)"),
    "ridge": ("hapticguide.pipeline.ridge", "run_ridge_stage",
              "ridge reference on each GRU variant's inputs, every fold (params: ridge)"),
}


def _protocol_stage(args: argparse.Namespace) -> int:
    module, function, _ = PROTOCOL_STAGES[args.command]
    run = getattr(importlib.import_module(module), function)  # imported on use: fast --help
    run(load_params(args.params), args.protocol)
    return 0


def _train(args: argparse.Namespace) -> int:
    from hapticguide.pipeline.train import run_train_stage

    results = run_train_stage(load_params(args.params), args.protocol, args.modality or None)
    for (method, fold, seed), m in results.items():
        print(f"{args.protocol} {method} fold {fold} seed {seed}: val loss "
              f"{m['best_val_loss']:.5f} (best epoch {m['best_epoch']}, stopped at "
              f"{m['stop_epoch']} by {m['stopped_by']}) -> {m['predictions']}")
    print("test metrics: hapticguide report, then hapticguide track (MLflow)")
    return 0


def _track(args: argparse.Namespace) -> int:
    from hapticguide.pipeline.track import run_track

    s = run_track(load_params(args.params))
    ev, rep = s["evaluation"], s["report"]
    made = sum(s["runs_made"].values())
    print(f"{s['store']}: {made} fold runs made from {len(s['runs_made'])} run journals; "
          f"{ev['files']} prediction files, test metrics logged on {ev['runs_updated']} fold "
          f"runs ({ev['runs_current']} already current), {ev['parents_updated']} parents "
          f"updated; report run {rep['run_id']}, {rep['parents_checked']} parents checked")
    for what, why in {**s["stale_journals"], **ev["without_run"]}.items():
        print(f"warning: {what}: {why}")
    if rep["parents_disagreeing"]:
        print(f"warning: parents whose fold means disagree with the files: "
              f"{', '.join(rep['parents_disagreeing'])}")
    return 0


def _adapt(args: argparse.Namespace) -> int:
    from hapticguide.pipeline.adapt import run_adapt_stage

    s = run_adapt_stage(load_params(args.params), args.modality)
    for row in s["summary"][args.modality]:
        k = "" if row["k"] is None else f" k={row['k']}"
        gap = row.get("gap_closure", {}).get("value")
        extra = "" if gap is None else (f", gap closure {gap:.2f}, vs none: "
                                        f"{row['vs_none']['verdict']}")
        print(f"{args.modality} {row['method']}{k}: MDE {row['MDE']:.4f} m, FDE "
              f"{row['FDE']:.4f} m{extra}")
    print(f"adapt@{args.modality}: {s['seconds']:.0f} s, {s['seconds_per_adaptation']:.2f} s "
          f"per adaptation; wrote {', '.join(s['files'])}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from hapticguide.evaluation.report import SUMMARY_KEYS, label
    from hapticguide.pipeline.report import run_report

    s = run_report(load_params(args.params), args.out_dir, track=not args.no_mlflow,
                   predictions_dir=args.predictions_dir, windows_dir=args.windows_dir)
    for protocol, methods in s["metrics"].items():
        if protocol in SUMMARY_KEYS:
            continue
        for method, m in methods.items():
            print(f"{protocol} {label(method)}: MDE {m['MDE']['mean']:.4f} ± "
                  f"{m['MDE']['std']:.4f} m, MAE {m['MAE']['mean']:.2f} ± "
                  f"{m['MAE']['std']:.2f} deg ({m['folds']} folds, {m['windows']} windows)")
    for protocol, rows in s["metrics"]["ablation"].items():
        for key, r in rows.items():
            b, a = (label(x) for x in key.split("_vs_"))
            print(f"{protocol} {b} vs {a}: dMDE {r['window_dMDE_m']:+.4f} m "
                  f"[{r['ci95_low']:+.4f}, {r['ci95_high']:+.4f}], p {r['p_sign_flip']:.2g}: "
                  f"{r['verdict']}")
    for note in s["skipped"]:
        print(f"skipped {note}")
    stale = [k for k, p in s["parents"].items() if not p["agrees"]]
    if stale:
        print(f"warning: MLflow parent runs disagree with the prediction files: {stale}",
              file=sys.stderr)
    run = f"; MLflow run {s['run_id']}" if s["run_id"] else ""
    print(f"wrote {len(s['files'])} files under {args.out_dir}{run}")
    return 0


def _at_least_one(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def _learning_curve(args: argparse.Namespace) -> int:
    from hapticguide.pipeline.learning_curve import run_learning_curve

    # the curve's verdicts need a seed SD, whatever the default profile trains
    params = _load(args.params, "train", seeds=args.seeds)
    s = run_learning_curve(params, args.sizes, args.work_dir, args.out_dir,
                           protocol=args.protocol, keep_raw=args.keep_raw)
    for n, order in s["ranking"].items():
        print(f"{n} sessions per participant: {' < '.join(order)}")
    stable = s["stable_from"]
    print(f"ranking stable from {stable} sessions per participant" if stable is not None
          else "ranking still changes at the largest sizes")
    print(f"wrote {args.out_dir}/learning_curve.{{md,csv,png,json}} "
          f"({s['wall_s_pipelines'] / 60:.1f} min of pipeline runs)")
    return 0


def _sweep_table(args: argparse.Namespace) -> int:
    from hapticguide.io import atomic_write_text
    from hapticguide.pipeline.sweep import dvc_exp_show, runs_of, sweep_markdown

    runs = runs_of(dvc_exp_show(args.rev, args.commits),
                   load_params(args.params).train.report_dir)
    if not runs:
        raise ValueError("no finished revision has the training metrics; run dvc repro and "
                         "the sweep first")
    text = sweep_markdown(runs, args.baseline or runs[0].name)
    if args.out:
        atomic_write_text(args.out, text)
    print(text, end="")
    return 0


def _ui(args: argparse.Namespace) -> int:
    import subprocess

    from hapticguide.pipeline import tracking
    exp_id = tracking.setup()
    # MLflow 3's UI opens new browsers on its GenAI pages; the workflow type shows the runs
    page = f"/#/experiments/{exp_id}?workflowType=machine_learning"
    if tracking.is_server(tracking.tracking_uri()):  # a team server is its own UI
        print(f"MLflow UI of the tracking server: open {tracking.tracking_uri().rstrip('/')}"
              f"{page}")
        return 0
    print(f"MLflow UI for {tracking.tracking_uri()}: open http://{args.host}:{args.port}{page}",
          flush=True)
    return subprocess.call([sys.executable, "-m", "mlflow", "ui", "--backend-store-uri",
                            tracking.tracking_uri(), "--host", args.host,
                            "--port", str(args.port)])


def _open_store_for(*models: str | None) -> None:
    """Point MLflow at the project's store when a model is an MLflow URI (``runs:/``,
    ``models:/<name>@champion``)."""
    if any(":/" in str(m) for m in models if m):
        from hapticguide.pipeline import tracking

        tracking.setup()


def _predict(args: argparse.Namespace) -> int:
    from hapticguide.serving.replay import run_predict

    _open_store_for(args.model, args.vae)
    out = Path(args.out)
    png = None if args.no_png else Path(args.png or out.with_suffix(".png"))
    video = None if args.no_video else Path(args.video or out.with_suffix(".mp4"))
    s = run_predict(Path(args.recording), args.model, out, load_params(args.params).ingest,
                    vae=args.vae, png=png, video=video, uncertainty=args.uncertainty)
    m = s["metrics"]
    score = (f"; MDE {m['MDE']:.4f} m, FDE {m['FDE']:.4f} m against the recording"
             if m else "")
    print(f"{s['ticks']} ticks: {s['predicted']} predicted, {s['filling_history']} filling "
          f"the history, {s['no_recorded_future']} without a recorded future, rejected "
          f"{s['rejected'] or 'none'}; stream breaks {s['stream_breaks'] or 'none'}{score}")
    if s["input_copy"] != "complete":
        print(f"warning: {s['input_copy']}", file=sys.stderr)
    print("wrote " + ", ".join(str(f) for f in (out, png, video) if f is not None))
    return 0


def _serve(args: argparse.Namespace) -> int:
    from hapticguide.serving.serve import run_serve

    s = run_serve(args.model, load_params(args.params).ingest, vae=args.vae, plan=args.plan,
                  record=Path(args.record) if args.record else None,
                  foxglove_port=args.foxglove_port if args.foxglove else None,
                  domain_id=args.domain)
    print(f"{s['ticks']} ticks: {s['predicted']} predicted, {s['filling_history']} filling "
          f"the history, {s['no_recorded_future']} without a recorded future, rejected "
          f"{s['rejected'] or 'none'}; stream breaks {s['stream_breaks'] or 'none'}; samples "
          f"{s['received']}, malformed {s['malformed'] or 'none'}, unexpected types "
          f"{s['unexpected_types'] or 'none'}, dropped "
          f"{s['dropped_samples'] or 'none'}; {s['tick_ms_median']} ms per tick (median)")
    return 0


def _play(args: argparse.Namespace) -> int:
    from hapticguide.serving.play import run_play

    s = run_play(Path(args.recording), args.rate, topics=args.topics, wait_s=args.wait,
                 domain_id=args.domain)
    print(f"published {sum(s['published'].values())} messages on {len(s['published'])} "
          f"topics in {s['seconds']} s (rate {s['rate']}); matched {s['matched'] or 'none'}"
          + (f"; skipped (not CDR) {s['skipped']}" if s["skipped"] else ""))
    return 0


def _export(args: argparse.Namespace) -> int:
    from hapticguide.serving.export import export_checkpoint

    _open_store_for(args.checkpoint)
    print(f"wrote {export_checkpoint(args.checkpoint, args.out)}")
    return 0


def _register(args: argparse.Namespace) -> int:
    from hapticguide.pipeline.model_registry import register_champions

    for r in register_champions(load_params(args.params), args.protocol,
                                args.modality or None):
        change = "new version" if r.new else "already registered"
        print(f"{r.uri} -> version {r.version} ({change}): run {r.run_id}, validation loss "
              f"{r.best_val_loss:.5f}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hapticguide", description=__doc__)
    variant_names = [v.name for v in registry.variants()]  # of the declared modalities
    variants_metavar = "{" + ",".join(variant_names) + "}"
    champion = f"models:/hapticguide-{registry.BASE}@champion"  # an example URI
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="parameter file (default: params.yaml)")
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="generate simulated MCAP sessions (params: sim)")
    sim.add_argument("--out-dir", help="override sim.out_dir")
    sim.add_argument("--sessions", type=int, help="override sim.sessions_per_participant")
    sim.add_argument("--workers", type=int, help="override sim.workers")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=_simulate)
    cal = sub.add_parser("calibrate", help="the simulator's model-free calibration figures "
                                           "from its truth file (params: calibration)")
    cal.set_defaults(func=_calibrate)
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
    for name, (_, _, text) in PROTOCOL_STAGES.items():
        cmd = sub.add_parser(name, help=text)
        cmd.add_argument("protocol", choices=["seen", "unseen"])
        cmd.set_defaults(func=_protocol_stage)
    tr = sub.add_parser("train", help="train the residual GRU of every variant on every fold "
                                      "as one stack (params: train)")
    tr.add_argument("protocol", choices=["seen", "unseen"])
    # no argparse choices: with nargs="*" they reject the empty default (bpo-9625); the
    # stage checks each variant against train.modalities
    tr.add_argument("modality", nargs="*", metavar=variants_metavar,
                    help="variants to train (default: all of train.modalities)")
    tr.set_defaults(func=_train)
    tk = sub.add_parser("track", help="give the MLflow store what it lacks of this "
                                      "workspace: the runs of the run journals, every "
                                      "prediction file's test metrics, the report")
    tk.set_defaults(func=_track)
    ada = sub.add_parser("adapt", help="few-shot adaptation of a variant's unseen models to "
                                       "each held-out participant (params: adapt)")
    ada.add_argument("modality", choices=variant_names)
    ada.set_defaults(func=_adapt)
    rep = sub.add_parser("report", help="tables, modality ablation, horizon curves and "
                                         "trajectory figures from every prediction file")
    rep.add_argument("--out-dir", default="reports", help="output folder (default: reports)")
    rep.add_argument("--predictions-dir", help="override train.predictions_dir")
    rep.add_argument("--windows-dir", help="override windows.out_dir (trajectory figures)")
    rep.add_argument("--no-mlflow", action="store_true", help="do not log an MLflow run")
    rep.set_defaults(func=_report)
    lc = sub.add_parser("learning-curve", help="retrain every variant at several data sizes "
                                               "(sessions per participant): not part of dvc repro")
    lc.add_argument("--sizes", type=int, nargs="+", default=[5, 8, 16, 24],
                    help="sessions per participant (default: 5 8 16 24)")
    lc.add_argument("--protocol", choices=["seen", "unseen"], default="seen")
    lc.add_argument("--seeds", type=_at_least_one, default=3,
                    help="training seeds per fold, 1..N (default: 3, so verdicts can be "
                         "decided; train.seeds is not used here)")
    lc.add_argument("--work-dir", default="data/learning_curve",
                    help="one pipeline folder per size (default: data/learning_curve)")
    lc.add_argument("--out-dir", default="reports/learning_curve",
                    help="table, figure and summary (default: reports/learning_curve)")
    lc.add_argument("--keep-raw", action="store_true", help="keep the simulated MCAP files")
    lc.set_defaults(func=_learning_curve)
    sw = sub.add_parser("sweep-table", help="validation loss of finished DVC experiments "
                                            "against a baseline (dvc exp show)")
    sw.add_argument("--rev", help="the baseline commit whose experiments to list "
                                  "(default: HEAD)")
    sw.add_argument("--commits", type=_at_least_one, default=1,
                    help="also the experiments of this many commits back (default: 1)")
    sw.add_argument("--baseline", help="the revision or experiment name the others are "
                                       "compared with (default: the baseline commit)")
    sw.add_argument("--out", help="also write the table to this Markdown file")
    sw.set_defaults(func=_sweep_table)
    ui = sub.add_parser("ui", help="the MLflow UI on this project's runs (prints the link "
                                   "that opens on the runs table)")
    ui.add_argument("--host", default="127.0.0.1", help="bind address (default: localhost)")
    ui.add_argument("--port", type=int, default=5000)
    ui.set_defaults(func=_ui)
    reg = sub.add_parser("register", help="register each variant's model of the current "
                                          "training run as models:/hapticguide-<variant>"
                                          "@champion (the robot loads it)")
    reg.add_argument("--protocol", choices=["seen", "unseen"], default="seen",
                     help="the training stage whose models to register (default: seen)")
    reg.add_argument("modality", nargs="*", metavar=variants_metavar,
                     help="variants (default: all of train.modalities)")
    reg.set_defaults(func=_register)
    ins = sub.add_parser("inspect", help="streams of MCAP files and what the topic map makes "
                                         "of them (params: ingest.topics)")
    ins.add_argument("files", nargs="+", help="MCAP files")
    ins.set_defaults(func=_inspect)
    pre = sub.add_parser("predict", help="replay a recording through a trained model: MCAP "
                                         "with predicted paths (Foxglove), PNG, MP4")
    pre.add_argument("recording", help="session MCAP (synchronized with params: ingest)")
    pre.add_argument("--model", required=True,
                     help="GRU checkpoint (models/gru/...pt) or MLflow URI of one "
                          f"(runs:/<id>/model, {champion})")
    pre.add_argument("--vae", help="the fold's VAE checkpoint (depth variants only)")
    pre.add_argument("--out", required=True, help="output MCAP")
    pre.add_argument("--png", help="figure (default: OUT with .png)")
    pre.add_argument("--video", help="MP4 video (default: OUT with .mp4)")
    pre.add_argument("--no-png", action="store_true", help="no figure")
    pre.add_argument("--no-video", action="store_true", help="no video")
    pre.add_argument("--uncertainty", action="store_true",
                     help="require the predicted Gaussians (a Gaussian-head model; a point "
                          "model is an error); a Gaussian-head model writes them anyway")
    pre.set_defaults(func=_predict)
    srv = sub.add_parser("serve", help="live predictions as a ROS 2 node over DDS: the topic "
                                       "map's streams in, the predict topics out")
    srv.add_argument("--model", required=True, help="GRU checkpoint (models/gru/...pt)")
    srv.add_argument("--vae", help="the fold's VAE checkpoint (depth variants only)")
    srv.add_argument("--plan", choices=["recorded", "hold"], default="recorded",
                     help="the robot's next 3 s: its actual motion (predictions 3 s late, "
                          "as predict) or its current command held (default: recorded)")
    srv.add_argument("--record", help="also write everything published to this MCAP")
    srv.add_argument("--foxglove", action="store_true",
                     help="Foxglove WebSocket server on 127.0.0.1 with inputs and predictions")
    srv.add_argument("--foxglove-port", type=int, default=8765, help="(default: 8765)")
    ply = sub.add_parser("play", help="publish a recording over DDS with its timing "
                                      "(like ros2 bag play)")
    ply.add_argument("recording", help="MCAP with ROS 2 (CDR) messages")
    ply.add_argument("--rate", type=float, default=1.0, help="speed-up (default: 1.0)")
    ply.add_argument("--topics", nargs="+", help="only these topics (default: all)")
    ply.add_argument("--wait", type=float, default=5.0,
                     help="seconds to wait for subscribers before starting (default: 5)")
    for cmd in (srv, ply):
        cmd.add_argument("--domain", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", 0)),
                         help="DDS domain (default: $ROS_DOMAIN_ID or 0)")
    srv.set_defaults(func=_serve)
    ply.set_defaults(func=_play)
    exp = sub.add_parser("export", help="GRU checkpoint -> self-contained torch.export "
                                        "program (.pt2), normalization included")
    exp.add_argument("checkpoint", help="GRU checkpoint (models/gru/...pt) or MLflow URI "
                                         f"({champion})")
    exp.add_argument("--out", required=True, help="output file (e.g. model.pt2)")
    exp.set_defaults(func=_export)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as err:  # ParamsError, IngestError: ValueErrors
        print(f"error: {err}", file=sys.stderr)
        return 2
    finally:
        # What is still alive is mostly the imported modules (torch's and mlflow's are
        # hundreds of thousands of objects): frozen, the full collection the interpreter
        # runs on its way out skips them (0.6 s at every stage's exit, measured: 0.15 s)
        gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
