"""The Gaussian head fitted on the frozen point model against the jointly trained one,
on every fold's validation windows (no test window is read).

Why: the jointly trained Gaussian models are a second training stack per ``train`` stage,
half of its time. :func:`hapticguide.models.frozen_head.fit_frozen_heads` fits only the
spread layer on the trained point model instead. This script takes, for both protocols
and every variant, the point checkpoints of ``models/gru/<protocol>-<variant>/`` and the
joint Gaussian ones of ``models/gru/<protocol>-gauss_<variant>/`` that ``dvc repro``
wrote, rebuilds each fold's inputs as the stage does
(:func:`hapticguide.data.fold_inputs.prepare_fold`), fits the frozen heads of a stage
(timed: wall and CPU seconds, hidden states included), and scores both Gaussian models and
the point model on the validation windows: the mean NLL in the training loss's units,
the position NLL in nats (metres), the raw Gaussian's 50/90/95 % coverage, the 90 %
ellipse's area, the MSE and the MDE. With ``--repro-log``, the stage's two stack times
are read from that ``dvc repro`` output (its progress bars).

Run from the repository root::

    MLFLOW_DISABLE_TELEMETRY=true .venv/bin/python reports/experiments/frozen_head/compare.py \\
        --repro-log /tmp/repro_base.log
"""

from __future__ import annotations

import argparse
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from hapticguide import registry
from hapticguide.config import load_params
from hapticguide.data.fold_inputs import FoldSetup, prepare_fold
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.data.predictions import gaussian_method
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.evaluation.metrics import spread_errors, spread_metrics_of, summarize
from hapticguide.io import atomic_write_json
from hapticguide.models import gaussian_head
from hapticguide.models.fold_model import checkpoint_path, predict_gaussian
from hapticguide.models.frozen_head import HeadFit, fit_frozen_heads, point_model
from hapticguide.models.gru import ResidualGRU, load_gru
from hapticguide.models.stacked_training import Trained

OUT = Path(__file__).resolve().parent
CPU = torch.device("cpu")
PROTOCOLS = ("seen", "unseen")
METHODS = ("joint", "frozen")  # the two Gaussian models compared; "point" is scored too
LEVELS = {"COV50": 0.5, "COV90": 0.9, "COV95": 0.95}
#: a stage's progress bar in the dvc repro output: protocol, variants, kind, elapsed m:s
BAR = re.compile(r"train (\w+) (\S+) \((MSE|Gaussian, NLL)\):.*?\[(\d+):(\d\d)<")


def stack_times(log: Path) -> dict[tuple[str, str, str], float]:
    """Seconds of each stage's point (``MSE``) and joint (``Gaussian, NLL``) stack, keyed
    ``(protocol, variant label, kind)``: the last update of each progress bar."""
    out = {}
    for line in re.split(r"[\r\n]", log.read_text(errors="replace")):
        if m := BAR.search(line):
            out[m[1], m[2], m[3]] = 60.0 * int(m[4]) + int(m[5])
    return out


def val_scores(model: ResidualGRU, setup: FoldSetup) -> dict[str, float]:
    """A model's figures on its fold's validation windows; the Gaussian ones for a model
    with a spread head only."""
    d = setup.val
    robot, state, target = (torch.as_tensor(a, dtype=torch.float32)
                            for a in (d.robot, d.state, d.target))
    with torch.inference_mode():
        out, spread = model.eval().predict(robot, state, d.target.shape[1])
    scores = {"MSE": float(torch.mean((out[..., :3] - target) ** 2))}
    if spread is None:
        return scores
    scores["NLL_loss"] = float(torch.mean(gaussian_head.nll(out[..., :3], spread, target)))
    pred, cov, _ = predict_gaussian(model, d, setup.norm, CPU)
    true = d.windows.human_world[:, d.windows.obs_steps:]
    spread_scores = spread_metrics_of(spread_errors(pred, true, cov))
    return {**scores, "NLL_nats": spread_scores["NLL"], "AREA90_m2": spread_scores["AREA90"],
            **{k: spread_scores[k] for k in LEVELS}, "MDE_m": summarize(pred, true)["MDE"]}


def seed_aware(values: Mapping[tuple[int, int], float]) -> dict[str, float]:
    """``{(fold, seed): value}`` as the training summary reports it: the mean over folds of
    the seed means, and the mean over folds of the seed SD (ddof 1); and the standard
    error of that mean over folds (SD of the fold means over the root of their number:
    for a paired difference, how far from 0 it is beyond seed and fold noise)."""
    folds = sorted({k for k, _ in values})
    per = [[v for (k, _), v in values.items() if k == fold] for fold in folds]
    means = [np.mean(x) for x in per]
    return {"mean": float(np.mean(means)),
            "seed_sd": float(np.mean([np.std(x, ddof=1) for x in per])),
            "fold_se": float(np.std(means, ddof=1) / np.sqrt(len(means)))}


def timed(fn: Callable[[], list[Trained]]) -> tuple[list[Trained], dict[str, float]]:
    """``fn()`` and its wall and CPU seconds (the machine is shared: CPU time is the
    steadier figure, wall time what a stage waits)."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, {"fit_wall": time.perf_counter() - wall, "fit_cpu": time.process_time() - cpu}


def compare_stage(params, protocol: str, variant: str, setups: Sequence[FoldSetup],
                  fit: HeadFit) -> dict:
    """One ``train@<protocol>-<variant>`` stage's models: frozen heads fitted, and every
    model's validation figures, seed-aware."""
    keys = [(s.fold, seed) for s in setups for seed in params.train.seed_list]
    by_fold = {s.fold: s for s in setups}
    point = [load_gru(checkpoint_path(params, protocol, variant, k, seed))[0].state_dict()
             for k, seed in keys]
    data = [(by_fold[k].train, by_fold[k].val) for k, _ in keys]
    frozen, seconds = timed(lambda: fit_frozen_heads(point, data, fit))
    models: dict[str, list[ResidualGRU]] = {
        "point": [point_model(sd, d) for sd, (_, d) in zip(point, data, strict=True)],
        "joint": [load_gru(checkpoint_path(params, protocol, gaussian_method(variant), k,
                                           seed))[0] for k, seed in keys],
        "frozen": []}
    for t, (_, d) in zip(frozen, data, strict=True):
        model = ResidualGRU(d.robot.shape[-1], d.state.shape[-1],
                            params.train.hidden, gaussian=True)
        model.load_state_dict(t.state_dict)
        models["frozen"].append(model)
    scores = {m: {key: val_scores(net, by_fold[key[0]]) for key, net in zip(keys, nets,
                                                                             strict=True)}
              for m, nets in models.items()}
    names = scores["joint"][keys[0]]
    figures = {m: {n: seed_aware({k: s[k][n] for k in keys}) for n in names if n in s[keys[0]]}
               for m, s in scores.items()}
    diff = {n: seed_aware({k: scores["frozen"][k][n] - scores["joint"][k][n] for k in keys})
            for n in names}
    return {
        "models": len(keys), "figures": figures, "frozen_minus_joint": diff,
        "frozen_mse_equals_point": all(scores["frozen"][k]["MSE"] == scores["point"][k]["MSE"]
                                       for k in keys),
        "frozen_reported_equals_scored_nll_max_abs": max(
            abs(t.best_val_loss - scores["frozen"][k]["NLL_loss"])
            for t, k in zip(frozen, keys, strict=True)),
        "fit_steps": {"best_min": min(t.best_epoch for t in frozen),
                      "best_max": max(t.best_epoch for t in frozen),
                      "stop_max": max(t.stop_epoch for t in frozen),
                      "stopped_by_max_steps": sum(t.stopped_by == "max_epochs" for t in frozen)},
        "seconds": seconds,
        "verdict": verdict(figures, diff)}


def verdict(figures: Mapping[str, Mapping[str, Mapping[str, float]]],
            diff: Mapping[str, Mapping[str, float]]) -> dict[str, bool]:
    """The rule, fixed before the run: the frozen head is no worse on a figure when its
    paired excess over the joint head (mean over folds of the seed means) is at most the
    joint head's seed SD of that figure: for the NLLs the excess itself, for a coverage
    the excess of its distance from the nominal level."""
    out = {n: diff[n]["mean"] <= figures["joint"][n]["seed_sd"] for n in ("NLL_loss", "NLL_nats")}
    for n, level in LEVELS.items():
        gap = {m: abs(figures[m][n]["mean"] - level) for m in METHODS}
        out[n] = gap["frozen"] - gap["joint"] <= figures["joint"][n]["seed_sd"]
    return out


def pooled(stages: Mapping[str, dict]) -> dict[str, dict[str, float]]:
    """Over the (protocol, variant) pairs, per figure: the mean frozen-minus-joint
    difference and in how many pairs the frozen head is worse (for a coverage: farther
    from its level)."""
    out = {}
    for n in ("NLL_loss", "NLL_nats", *LEVELS):
        if n in LEVELS:
            excess = [abs(st["figures"]["frozen"][n]["mean"] - LEVELS[n])
                      - abs(st["figures"]["joint"][n]["mean"] - LEVELS[n])
                      for st in stages.values()]
        else:
            excess = [st["frozen_minus_joint"][n]["mean"] for st in stages.values()]
        out[n] = {"mean_excess": float(np.mean(excess)),
                  "pairs_worse": int(sum(e > 0 for e in excess)), "pairs": len(excess)}
    return out


def table(stages: Mapping[str, dict]) -> str:
    """The README's markdown table."""
    def pm(f: Mapping[str, float], digits: int) -> str:
        return f"{f['mean']:.{digits}f} ± {f['seed_sd']:.{digits}f}"

    rows = ["| stage | NLL joint | NLL frozen | Δ NLL (± fold SE) | nats joint | nats frozen | "
            "COV50/90/95 joint | COV50/90/95 frozen | MSE Δ vs point (joint) | "
            "joint stack s | fit s |", "|" + "---|" * 11]
    for name, st in stages.items():
        f, d = st["figures"], st["frozen_minus_joint"]
        covs = {m: "/".join(f"{f[m][n]['mean']:.3f}" for n in LEVELS) for m in METHODS}
        mse = f["joint"]["MSE"]["mean"] / f["point"]["MSE"]["mean"] - 1
        rows.append(
            f"| {name} | {pm(f['joint']['NLL_loss'], 3)} | {pm(f['frozen']['NLL_loss'], 3)} | "
            f"{d['NLL_loss']['mean']:+.3f} ± {d['NLL_loss']['fold_se']:.3f} | "
            f"{pm(f['joint']['NLL_nats'], 3)} | {pm(f['frozen']['NLL_nats'], 3)} | "
            f"{covs['joint']} | {covs['frozen']} | "
            f"{100 * mse:+.1f} % | {st['seconds'].get('joint_stack', float('nan')):.0f} | "
            f"{st['seconds']['fit_wall']:.1f} |")
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--repro-log", type=Path, help="dvc repro output with the stack times")
    args = ap.parse_args(argv)
    params = load_params(args.params)
    torch.set_num_threads(params.train.threads)
    folds = load_folds(params.folds.out)
    wa = window_arrays(load_windows(params.windows.out_dir))
    times = stack_times(args.repro_log) if args.repro_log else {}
    fit = HeadFit()
    stages = {}
    for protocol in PROTOCOLS:
        for variant in params.train.modalities:
            setups = [prepare_fold(params, protocol, variant, f, wa)
                      for f in iter_folds(folds, protocol)]
            st = compare_stage(params, protocol, variant, setups, fit)
            label = registry.label(variant)
            for kind, key in (("MSE", "point_stack"), ("Gaussian, NLL", "joint_stack")):
                if (protocol, label, kind) in times:
                    st["seconds"][key] = times[protocol, label, kind]
            stages[f"{protocol}-{variant}"] = st
            print(f"{protocol}-{variant}: {st['verdict']} {st['seconds']}", flush=True)
    atomic_write_json({"fit": asdict(fit), "threads": params.train.threads,
                       "levels": LEVELS, "pooled": pooled(stages), "stages": stages},
                      OUT / "results.json")
    print(table(stages))


if __name__ == "__main__":
    main()
