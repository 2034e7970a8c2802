"""``uncertainty.md`` / ``uncertainty.json`` / ``plots/coverage_<protocol>.png``: how good
the predicted Gaussians are, and whether the Gaussian head beats a point model's.

Every prediction file with a spread (:class:`hapticguide.data.predictions.Spread`) is
scored per window and step (:data:`hapticguide.evaluation.metrics.SPREAD_METRICS`: NLL of
the true position, coverage of the 50 / 90 / 95 % ellipses, area of the 90 % ellipse),
as predicted and after the split-conformal recalibration fitted on each fold's validation
windows, plus the whole-file scores (minADE/minFDE of 20 sampled paths, miscalibration
area). Methods with a spread: each variant's GRU with the Gaussian head
(``gauss_<variant>``), and every point predictor given the Gaussian of its validation
residuals (the GRU variants, the baselines): the yardstick a learned spread must beat.

Verdicts (:func:`hapticguide.evaluation.verdicts.compare_methods`, paired by window,
sessions as clusters, seed-aware): per variant the Gaussian head against the same
variant's point model with its residual Gaussian on NLL (as predicted and recalibrated),
and on the mean path's MDE (is the head's mean no worse?); and the paper's ablation
pairs among the Gaussian heads on NLL (does a modality sharpen the distribution?).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hapticguide.data.predictions import gaussian_method
from hapticguide.evaluation.metrics import (
    CALIBRATED,
    FILE_SCORES,
    SPREAD_METRICS,
    SPREAD_VERDICT_METRIC,
    VERDICT_METRIC,
    Metric,
    recalibrated,
)
from hapticguide.evaluation.report import (
    DASH,
    FoldEval,
    colors,
    comparisons,
    label,
    line_style,
    method_rank,
    seed_sd,
    variants,
)
from hapticguide.evaluation.uncertainty import conformal_minimum
from hapticguide.evaluation.verdicts import compare_methods, seed_sd_key, window_key
from hapticguide.io import atomic_path

Evals = Mapping[str, Mapping[int, FoldEval]]  #: one protocol: method -> fold -> FoldEval
LEVEL = 0.9  #: the region the done criterion and the figure follow
BAND = (0.87, 0.93)  #: what "covers 90 %" is taken to mean per horizon step


def spread_methods(evals: Evals) -> list[str]:
    """The methods whose files carry a predicted Gaussian, in report order."""
    return sorted((m for m, folds in evals.items()
                   if all(ev.spread for ev in folds.values())), key=method_rank)


def _fold_stats(folds: Mapping[int, FoldEval], name: str) -> dict[str, Any]:
    vals = np.array([folds[k].metrics[name] for k in sorted(folds)])
    return {"mean": float(vals.mean()), "std": float(vals.std()),
            "seed_sd": seed_sd(folds.values(), name)}


def per_step(folds: Mapping[int, FoldEval], key: str) -> list[float]:
    """Mean over folds of each step's window mean of error ``key``."""
    return np.mean([ev.errors[key].mean(axis=0) for ev in folds.values()], axis=0).tolist()


def per_participant(folds: Mapping[int, FoldEval], key: str) -> dict[str, float]:
    """Mean of error ``key`` over each participant's windows (and steps), all folds pooled:
    under ``unseen`` a participant's windows are one fold's test set."""
    sums: dict[str, list[float]] = {}
    for ev in folds.values():
        for part, mean in ev.keys.assign(v=ev.errors[key].mean(axis=1)).groupby(
                "participant")["v"]:
            sums.setdefault(part, []).extend(mean.tolist())
    return {part: float(np.mean(v)) for part, v in sorted(sums.items())}


def summarize_protocol(evals: Evals, **kwargs: Any) -> dict[str, Any]:
    """One protocol's figures: per method with a spread its scores (raw, recalibrated,
    whole-file), the per-step coverage of the 90 % region, and the verdicts."""
    methods = spread_methods(evals)
    inside = next(m for m in SPREAD_METRICS if m.name == f"COV{round(100 * LEVEL)}")
    out: dict[str, Any] = {"methods": {}, "verdicts": {}, "ablation_NLL": {}}
    for method in methods:
        folds = evals[method]
        out["methods"][method] = {
            "label": label(method), "folds": len(folds),
            "seeds": next(iter(folds.values())).seeds,
            "conformal_windows_min": min(ev.conformal_windows for ev in folds.values()),
            "raw": {m.name: _fold_stats(folds, m.name) for m in SPREAD_METRICS},
            "calibrated": {m.name: _fold_stats(folds, m.name + CALIBRATED)
                           for m in SPREAD_METRICS},
            "file": {s: _fold_stats(folds, s) for s in FILE_SCORES},
            "coverage90_per_step": {"raw": per_step(folds, inside.error.key),
                                    "calibrated": per_step(folds, inside.error.key
                                                           + CALIBRATED)},
            "area90_per_step": per_step(folds, "area90_m2" + CALIBRATED),
            "coverage90_per_participant": per_participant(folds, inside.error.key
                                                          + CALIBRATED)}
    nll, nll_cal = SPREAD_VERDICT_METRIC, recalibrated(SPREAD_VERDICT_METRIC)
    for v in variants():
        g = gaussian_method(v)
        if g in methods and v in methods:
            out["verdicts"][f"{g}_vs_{v}"] = {
                "NLL": compare_methods(evals[g], evals[v], metric=nll, **kwargs),
                "NLL_cal": compare_methods(evals[g], evals[v], metric=nll_cal, **kwargs),
                "MDE": compare_methods(evals[g], evals[v], metric=VERDICT_METRIC, **kwargs)}
    for b, a in comparisons():
        gb, ga = gaussian_method(b), gaussian_method(a)
        if b in variants() and a in variants() and gb in methods and ga in methods:
            out["ablation_NLL"][f"{gb}_vs_{ga}"] = compare_methods(evals[gb], evals[ga],
                                                                   metric=nll, **kwargs)
    return out


def summarize_uncertainty(evals: Mapping[str, Evals], **kwargs: Any) -> dict[str, Any]:
    """``{protocol: summarize_protocol(...)}`` (``uncertainty.json``)."""
    return {p: summarize_protocol(evals[p], **kwargs) for p in sorted(evals)}


def _cell(stats: Mapping[str, Any], decimals: int) -> str:
    return f"{stats['mean']:.{decimals}f} ± {stats['std']:.{decimals}f}"


def _scores_table(rows: Mapping[str, Any], part: str, extra: Sequence[str]) -> list[str]:
    head = [f"{m.name} [{m.unit}]" for m in SPREAD_METRICS] + list(extra)
    lines = ["| Method | " + " | ".join(head) + " |", "|" + " --- |" * (len(head) + 1)]
    for e in rows.values():
        cells = [_cell(e[part][m.name], m.decimals) for m in SPREAD_METRICS]
        cells += [_cell(e["file"][s], 4) for s in extra]
        lines.append(f"| {e['label']} | " + " | ".join(cells) + " |")
    return lines


def verdict_row(name: str, r: Mapping[str, Any], metric: Metric) -> str:
    sd = r[seed_sd_key(metric)]
    return (f"| {name} | {r[window_key(metric)]:+.4f} [{r['ci95_low']:+.4f}, "
            f"{r['ci95_high']:+.4f}] | {r['p_sign_flip']:.2g} | {r['seeds']} "
            f"({DASH if sd is None else f'{sd:.4f}'}) | {r['verdict']} |")


def uncertainty_markdown(summary: Mapping[str, Any]) -> str:
    """The markdown of :func:`summarize_uncertainty`."""
    lo, hi = BAND
    parts = ["# Where the person may be: the predicted Gaussians", "",
             "Scores of every method that predicts a Gaussian of the person's position per "
             "future tick: each variant's GRU with the Gaussian head (trained by NLL), and "
             "every point predictor given the Gaussian of its residuals on the fold's "
             "validation windows (per tick, in the robot's frame). NLL: negative "
             "log-likelihood of the true position (nats, lower is better); COVp: share of "
             "true positions inside the predicted p ellipse (calibrated: p); AREA90: mean "
             "area of the 90 % ellipse (sharpness); MISCAL: mean |coverage - p| over "
             "p = 1..99 %; minADE20/minFDE20: best of 20 paths sampled from the Gaussians "
             "(independent ticks). Mean ± std over folds. *Recalibrated*: each tick's "
             "covariance times the split-conformal factor fitted on the fold's validation "
             f"windows, so that the 90 % region covers 90 % there. Target: {lo}-{hi} at "
             "every tick on the test windows.", ""]
    for protocol, s in summary.items():
        rows = s["methods"]
        parts += [f"## {protocol}", ""]
        if not rows:
            parts += ["No prediction file with a spread.", ""]
            continue
        parts += ["As predicted:", "", *_scores_table(rows, "raw", FILE_SCORES[:3]), "",
                  "Recalibrated on the validation windows:", "",
                  *_scores_table(rows, "calibrated", FILE_SCORES[3:]), ""]
        few = [e["label"] for e in rows.values()
               if e["conformal_windows_min"] < conformal_minimum(LEVEL)]
        if few:
            parts += [f"Fitted on fewer than {conformal_minimum(LEVEL)} validation windows in "
                      f"some fold (the conformal guarantee does not hold; the largest "
                      f"validation distance was used): {', '.join(few)}.", ""]
        steps = len(next(iter(rows.values()))["coverage90_per_step"]["calibrated"])
        parts += ["Coverage of the 90 % region per prediction tick, recalibrated (ticks "
                  f"outside {lo}-{hi} in bold):", "",
                  "| Method | " + " | ".join(str(i + 1) for i in range(steps)) + " |",
                  "|" + " --- |" * (steps + 1)]
        for e in rows.values():
            cov = e["coverage90_per_step"]["calibrated"]
            parts.append(f"| {e['label']} | " + " | ".join(
                f"{c:.3f}" if lo <= c <= hi else f"**{c:.3f}**" for c in cov) + " |")
        people = list(next(iter(rows.values()))["coverage90_per_participant"])
        parts += ["", "Coverage of the 90 % region per participant (all ticks of the "
                  "participant's test windows, recalibrated):", "",
                  "| Method | " + " | ".join(people) + " |", "|" + " --- |" * (len(people) + 1)]
        for e in rows.values():
            cov = e["coverage90_per_participant"]
            parts.append(f"| {e['label']} | " + " | ".join(
                f"{cov[q]:.3f}" if lo <= cov[q] <= hi else f"**{cov[q]:.3f}**"
                for q in people) + " |")
        parts += ["", "Verdicts, B vs A (differences B - A per window; session-cluster "
                  "bootstrap CI and sign-flip p; seed SD of the difference; the verdict "
                  "needs p < 0.05, a CI without 0 and |Δ| above twice the seed SD):", "",
                  "| B vs A, metric | Δ [95 % CI] | p | Seeds (seed SD) | Verdict |",
                  "| --- | --- | --- | --- | --- |"]
        metrics = {"NLL": SPREAD_VERDICT_METRIC, "NLL_cal": recalibrated(SPREAD_VERDICT_METRIC),
                   "MDE": VERDICT_METRIC}
        for pair, by in s["verdicts"].items():
            b, a = pair.split("_vs_")
            for key, metric in metrics.items():
                parts.append(verdict_row(f"{label(b)} vs {label(a)}, {key}", by[key],
                                          metric))
        for pair, r in s["ablation_NLL"].items():
            b, a = pair.split("_vs_")
            parts.append(verdict_row(f"{label(b)} vs {label(a)}, NLL", r,
                                      SPREAD_VERDICT_METRIC))
        parts.append("")
    return "\n".join(parts)


def plot_coverage(protocol: str, summary: Mapping[str, Any], path: Path | str) -> None:
    """Coverage of the 90 % region per tick (dotted: as predicted; solid: recalibrated;
    grey band: 0.87-0.93) and the recalibrated 90 % ellipse's mean area, per method."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 4.2), layout="constrained")
    cov_ax, area_ax = fig.subplots(1, 2)
    palette = colors()
    for method, e in summary["methods"].items():
        steps = np.arange(1, len(e["area90_per_step"]) + 1)
        color = palette.get(method)
        cov_ax.plot(steps, e["coverage90_per_step"]["calibrated"], color=color,
                    ls=line_style(method), marker="o", ms=3, label=e["label"])
        cov_ax.plot(steps, e["coverage90_per_step"]["raw"], color=color, alpha=0.4, lw=1)
        area_ax.plot(steps, e["area90_per_step"], color=color, ls=line_style(method),
                     marker="o", ms=3, label=e["label"])
    cov_ax.axhspan(*BAND, color="0.85", zorder=0)
    cov_ax.axhline(LEVEL, color="k", lw=0.8)
    cov_ax.set(xlabel="prediction step", ylabel="share of true positions inside",
               title="coverage of the 90 % ellipse (thin: as predicted)")
    area_ax.set(xlabel="prediction step", ylabel="m²", yscale="log",
                title="area of the recalibrated 90 % ellipse")
    for ax in (cov_ax, area_ax):
        ax.grid(alpha=0.3)
    fig.legend(*cov_ax.get_legend_handles_labels(), loc="outside right center", fontsize=7)
    fig.suptitle(f"{protocol}: the predicted Gaussians on the test windows (mean over folds)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)

