"""The report's figures of errors: per-horizon curves (``plots/horizon_<protocol>.*``) and
the paper's Fig. 5 analogue (``plots/trajectories_<protocol>.png``); formats in
:mod:`hapticguide.evaluation.report`'s docstring."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hapticguide.data.predictions import read_predictions
from hapticguide.evaluation.metrics import DE, STEP_ERRORS
from hapticguide.evaluation.report import (
    BASELINE,
    KEY,
    RHD,
    SEED,
    FoldEval,
    R,
    colors,
    label,
    line_style,
    method_order,
    method_rank,
    plot_names,
    seed_spread,
)

TRAJECTORY_METHODS = (BASELINE, R, RHD)  #: drawn in the trajectory figure when run
N_TRAJECTORIES = 4


class NothingToPlotError(ValueError):
    """The trajectory figure has no window to show (the report goes on without it)."""


# --------------------------------------------------------------------------------------
# horizon curves
# --------------------------------------------------------------------------------------


def horizon_frame(protocol_evals: Mapping[str, Mapping[int, FoldEval]]) -> pd.DataFrame:
    """Long per-step errors of one protocol (mean and std over folds of fold means, and the
    seed SD of the displacement error: mean over folds of the std over seeds of the fold's
    per-step mean, NaN for a trained method with one seed, 0 for a deterministic one)."""
    rows = []
    for method in sorted(protocol_evals, key=method_rank):
        folds = [protocol_evals[method][k] for k in sorted(protocol_evals[method])]
        curves = {e.key: np.stack([f.errors[e.key].mean(axis=0) for f in folds])
                  for e in STEP_ERRORS}
        steps = folds[0].de.shape[1]
        seed_sd_de = seed_spread(folds, lambda f: f.seed_de.mean(axis=1))
        if seed_sd_de is None:
            seed_sd_de = np.full(steps, np.nan)
        for s in range(steps):
            rows.append({"method": method, "step": s + 1,
                         **{k: float(c[:, s].mean()) for k, c in curves.items()},
                         **{f"{k}_std": float(c[:, s].std()) for k, c in curves.items()},
                         f"{DE.key}_seed_sd": float(seed_sd_de[s]), "label": label(method)})
    keys = [e.key for e in STEP_ERRORS]
    return pd.DataFrame(rows, columns=["method", "step", *keys, *(f"{k}_std" for k in keys),
                                       f"{DE.key}_seed_sd", "label"])


def horizon_wide(long: pd.DataFrame, value: str) -> pd.DataFrame:
    """``step`` + one column per method (every :func:`method_order` method, empty if not
    run), named by :func:`plot_names`."""
    steps = sorted(long["step"].unique())
    out = pd.DataFrame({"step": steps})
    order, names = method_order(), plot_names()
    methods = [*order, *sorted(set(long["method"]) - set(order))]
    for m in methods:
        sel = long[long["method"] == m].set_index("step")[value]
        out[names.get(m, m)] = [sel.get(s, np.nan) for s in steps]
    return out


def _figure(**kwargs: Any):
    from matplotlib.figure import Figure  # no pyplot: no global backend state (Agg canvas)

    return Figure(**kwargs)


def plot_horizon(long: pd.DataFrame, protocol: str, tick_s: float, path: Path) -> None:
    fig = _figure(figsize=(10, 4), layout="constrained")
    axes = fig.subplots(1, 2)
    palette = colors()
    for method in sorted(long["method"].unique(), key=method_rank):
        d = long[long["method"] == method]
        for ax, col in ((axes[0], "DE_m"), (axes[1], "AE_deg")):
            (line,) = ax.plot(d["step"], d[col], marker="o", ms=3, label=label(method),
                              color=palette.get(method),
                              ls=line_style(method))
            ax.fill_between(d["step"], d[col] - d[f"{col}_std"], d[col] + d[f"{col}_std"],
                            color=line.get_color(), alpha=0.15, lw=0)
            if col == "DE_m" and (d["DE_m_seed_sd"] > 0).any():  # seed band: retraining
                ax.fill_between(d["step"], d[col] - d["DE_m_seed_sd"],
                                d[col] + d["DE_m_seed_sd"], color=line.get_color(), alpha=0.4,
                                lw=0)
    dt = f" (Δt = {tick_s * 1000:.0f} ms)" if math.isfinite(tick_s) else ""
    for ax, what in ((axes[0], "displacement error [m]"), (axes[1], "angle error [deg]")):
        ax.set_xlabel(f"prediction step{dt}")
        ax.set_ylabel(what)
        ax.grid(alpha=0.3)
        ax.set_xticks(sorted(long["step"].unique()))
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{protocol}: error per prediction step, mean ± std over folds (dark band: "
                 "± seed SD, where several seeds were trained)")
    fig.savefig(path, dpi=120)


# --------------------------------------------------------------------------------------
# trajectory figures (paper Fig. 5)
# --------------------------------------------------------------------------------------


def choose_windows(protocol_evals: Mapping[str, Mapping[int, FoldEval]], n: int,
                   seed: int = SEED) -> tuple[int, list[str], pd.DataFrame]:
    """(fold, methods, keys) of ``n`` seeded test windows every plotted method predicted.

    Methods: :data:`TRAJECTORY_METHODS` that were run (else the first three run); fold: the
    lowest fold they all have; keys: every window present in all their files, in a seeded
    random order that takes one window per session first (:func:`plot_trajectories` then
    prefers, in this order, windows in which the person walks).
    """
    methods = [m for m in TRAJECTORY_METHODS if m in protocol_evals]
    if not methods:
        methods = sorted(protocol_evals, key=method_rank)[:3]
    folds = sorted(set.intersection(*(set(protocol_evals[m]) for m in methods)))
    if not folds:
        raise ValueError("the plotted methods share no fold")
    fold = folds[0]
    keys = protocol_evals[methods[0]][fold].keys
    for m in methods[1:]:
        keys = keys.merge(protocol_evals[m][fold].keys, on=KEY, how="inner")
    keys = keys.sort_values(KEY).reset_index(drop=True)
    if keys.empty:
        raise NothingToPlotError(f"fold {fold}: no window is in every file of {methods}")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(keys))
    picked: list[int] = []
    seen_sessions: set[tuple[str, str]] = set()
    for idx in order:  # one window per session first
        s = (keys.at[idx, "participant"], keys.at[idx, "session"])
        if s not in seen_sessions:
            picked.append(int(idx))
            seen_sessions.add(s)
    first = set(picked)
    picked += [int(i) for i in order if int(i) not in first]
    return fold, methods, keys.iloc[picked].reset_index(drop=True)


def plot_trajectories(protocol: str, protocol_evals: Mapping[str, Mapping[int, FoldEval]],
                      windows_dir: Path, path: Path, n: int = N_TRAJECTORIES,
                      seed: int = SEED) -> dict[str, Any]:
    """Fig. 5 analogue; returns what was plotted (fold, methods, window keys)."""
    from hapticguide.data.windows import load_windows, window_arrays

    fold, methods, candidates = choose_windows(protocol_evals, n, seed)
    candidates = candidates.iloc[:max(50, 10 * n)]  # a pool: load few sessions' windows
    sessions = sorted({f"{p}/{s}" for p, s in zip(candidates["participant"],
                                                  candidates["session"], strict=True)})
    wa = window_arrays(load_windows(windows_dir, sessions=sessions, strict=False))
    index = {(p, s, int(t)): i for i, (p, s, t) in
             enumerate(zip(wa.participant, wa.session, wa.start_t_ns, strict=True))}
    preds = {m: read_predictions(protocol_evals[m][fold].path) for m in methods}
    rows = {m: {(p, s, int(t)): i for i, (p, s, t) in
                enumerate(zip(pr.participant, pr.session, pr.start_t_ns, strict=True))}
            for m, pr in preds.items()}
    # prefer windows in which the person walks (the paper's examples do)
    chosen, still = [], []
    for key in candidates.itertuples(index=False, name=None):
        key = (str(key[0]), str(key[1]), int(key[2]))
        if key not in index:
            raise ValueError(f"window {key} of {protocol_evals[methods[0]][fold].path} is not "
                             f"in the window shards under {windows_dir}: shards and "
                             "predictions come from different runs (rerun the pipeline)")
        hw = wa.human_world[index[key]]
        moving = np.hypot(*(hw[-1, :2] - hw[wa.obs_steps - 1, :2])) >= 0.5
        (chosen if moving else still).append(key)
    keys = (chosen + still)[:n]

    cols = 2 if len(keys) > 1 else 1
    nrows = math.ceil(len(keys) / cols)
    fig = _figure(figsize=(5.5 * cols, 5 * nrows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, cols)).reshape(-1)
    obs = wa.obs_steps
    for ax, key in zip(axes, keys, strict=False):
        i = index[key]
        robot, human = wa.robot_world[i], wa.human_world[i]
        for m in methods:
            true = preds[m].true[rows[m][key]]
            if not np.allclose(true, human[obs:], atol=1e-6):
                raise ValueError(f"{protocol_evals[m][fold].path}: true poses of window {key} "
                                 f"differ from the window shards under {windows_dir}")
        ax.plot(robot[:, 0], robot[:, 1], ":", color="0.45", lw=1.5, label="robot")
        ax.plot(robot[wa.history + obs - 1, 0], robot[wa.history + obs - 1, 1], "s",
                color="0.45", ms=5, label="robot at the last observed tick")
        ax.plot(human[:, 0], human[:, 1], ":", color="k", lw=1.5, label="person (true)")
        ax.plot(human[:obs, 0], human[:obs, 1], "o", color="k", ms=3,
                label="person (observed)")
        for m in methods:
            pred = preds[m].pred[rows[m][key]]
            xy = np.vstack([human[obs - 1, :2], pred[:, :2]])
            ax.plot(xy[:, 0], xy[:, 1], "-", lw=2.5, color=colors().get(m), label=label(m))
        session_start = wa.start_t_ns[(wa.participant == key[0]) & (wa.session == key[1])].min()
        ax.set_title(f"{key[0]}/{key[1]}, t = {(key[2] - session_start) / 1e9:.2f} s "
                     f"(fold {fold})", fontsize=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
    for ax in axes[len(keys):]:
        ax.set_visible(False)
    if keys:
        axes[0].legend(fontsize=8, loc="best")
    tick_s = protocol_evals[methods[0]][fold].tick_s
    fig.suptitle(f"{protocol}: {wa.obs_steps * tick_s:g} s observed, "
                 f"{wa.pred_steps * tick_s:g} s predicted (world frame; dotted: true paths, "
                 "bold: predictions)")
    fig.savefig(path, dpi=120)
    return {"fold": fold, "methods": methods,
            "windows": [{"participant": p, "session": s, "start_t_ns": t}
                        for p, s, t in keys]}
