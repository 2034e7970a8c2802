"""The predicted Gaussians against the simulator's own truth (``uncertainty.md``, section
"Against the simulator's truth"; ``plots/replica_spread.png``).

A recording gives one future per past; the simulator gives many. At a tick of every
simulated session the truth file (:mod:`hapticguide.sim.truth`) holds the recorded future
and replays of the person with other person noise after the tick, over the same robot path
and the same past: samples of the person's true conditional future. Every test window whose
last observed tick is such an instant (matched by participant, session and the stamp of the
first predicted tick; every session is a test session of some fold, so each instant is
scored once per fold file that holds it) is scored per predicted tick:

* **spread ratio**: ``sqrt(trace Σ_pred / trace Σ_true)``, ``Σ_true`` the replicas' sample
  covariance. 1 is the true spread. A predictor sees only the sensors, not the state the
  replicas share (the person's momentary pace and turn preferences, a hesitation under
  way), so even a perfect one is wider than the replicas: a ratio somewhat above 1 is
  right, a ratio below 1 is overconfidence;
* **replica NLL**: the mean negative log-likelihood of the replicas' positions under the
  predicted Gaussian, beside the replicas' own Gaussian (their sample mean and covariance,
  fitted on themselves: what no Gaussian beats on these samples);
* **mean offset**: the distance from the predicted mean to the replicas' mean, in units of
  the true RMS spread.

Recordings without simulator truth (real data) match nothing; the section says so.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hapticguide.data.predictions import Predictions
from hapticguide.evaluation.report import colors, label, line_style
from hapticguide.evaluation.uncertainty import gaussian_nll
from hapticguide.io import atomic_path

#: (participant, session, stamp of the first future tick) -> positions (replicas, ticks, 2):
#: :func:`hapticguide.sim.truth.futures_by_window`
Futures = Mapping[tuple[str, str, int], np.ndarray]
QUANTILES = (0.25, 0.5, 0.75)  #: of the spread ratio over windows, per tick


def sample_covariance(x: np.ndarray) -> np.ndarray:
    """Per tick covariance ``(ticks, 2, 2)`` of positions ``(replicas, ticks, 2)``."""
    r = x - x.mean(0)
    return np.einsum("rti,rtj->tij", r, r) / (len(x) - 1)


def score_file(p: Predictions, futures: Futures) -> dict[str, np.ndarray]:
    """Per matched window and tick ``(m, ticks)``: ``ratio`` / ``ratio_cal``, ``nll`` /
    ``nll_cal`` (mean over replicas), ``nll_own`` (under the replicas' own Gaussian),
    ``offset`` (mean offset / true RMS spread) and ``true_sd`` (the replicas' RMS spread,
    m). Ticks: the fewer of the prediction's and the replicas'."""
    assert p.spread is not None
    keys = zip(p.participant.astype(str), p.session.astype(str),
               p.t_ns[:, 0].astype(np.int64), strict=True)
    rows = [(i, futures[key]) for i, key in enumerate(keys) if key in futures]
    empty = np.zeros((0, p.pred.shape[1]))
    names = ("ratio", "ratio_cal", "nll", "nll_cal", "nll_own", "offset", "true_sd")
    if not rows:
        return dict.fromkeys(names, empty)
    idx = np.array([i for i, _ in rows])
    steps = min(p.pred.shape[1], rows[0][1].shape[1])
    x = np.stack([f[:, :steps] for _, f in rows])  # (m, replicas, steps, 2)
    mean = p.pred[idx, :steps, :2]
    true_cov = np.stack([sample_covariance(f) for f in x])  # (m, steps, 2, 2)
    true_var = np.trace(true_cov, axis1=-2, axis2=-1)
    out: dict[str, np.ndarray] = {}
    for suffix, cov in (("", p.spread.cov), ("_cal", p.spread.calibrated())):
        c = cov[idx, :steps]
        out["ratio" + suffix] = np.sqrt(np.trace(c, axis1=-2, axis2=-1) / true_var)
        out["nll" + suffix] = gaussian_nll(mean[:, None], c[:, None], x).mean(1)
    out["nll_own"] = gaussian_nll(x.mean(1, keepdims=True), true_cov[:, None], x).mean(1)
    out["offset"] = np.linalg.norm(mean - x.mean(1), axis=-1) / np.sqrt(true_var)
    out["true_sd"] = np.sqrt(true_var)
    return out


def summarize_replicas(files: Sequence[tuple[Path, Predictions]],
                       futures: Futures) -> dict[str, Any]:
    """Per protocol and method with a spread: matched windows, and per tick the spread
    ratio's quartiles (as predicted and recalibrated), the mean replica NLL (both), the
    replicas' own NLL, the median mean offset and the median true RMS spread, every fold and
    seed file pooled. ``files``: :func:`~hapticguide.data.predictions.spread_predictions`."""
    pooled: dict[tuple[str, str], list[dict[str, np.ndarray]]] = {}
    for _, p in files:
        pooled.setdefault((p.protocol, p.method), []).append(score_file(p, futures))
    out: dict[str, Any] = {}
    for (protocol, method), scores in sorted(pooled.items()):
        s = {k: np.concatenate([f[k] for f in scores]) for k in scores[0]}
        entry = out.setdefault(protocol, {"instants": len(futures), "methods": {}})
        if not len(s["ratio"]):
            continue
        entry["methods"][method] = {
            "windows": len(s["ratio"]), "files": len(scores),
            **{f"ratio{suffix}": {f"q{round(100 * q)}": np.quantile(
                s["ratio" + suffix], q, axis=0).tolist() for q in QUANTILES}
               for suffix in ("", "_cal")},
            **{k: s[k].mean(0).tolist() for k in ("nll", "nll_cal", "nll_own")},
            "offset_median": np.median(s["offset"], axis=0).tolist(),
            "true_spread_m_median": np.median(s["true_sd"], axis=0).tolist()}
    return out


def replica_markdown(summary: Mapping[str, Any]) -> list[str]:
    """The section's lines of ``uncertainty.md``."""
    lines = ["## Against the simulator's truth", "",
             "At one tick of every simulated session the simulator replayed the person with "
             "other person noise after the tick (the same robot path and past): samples of "
             "the true future. Per test window ending at such a tick: the ratio of the "
             "predicted to the replicas' RMS spread (1: the true spread; a predictor that "
             "sees only the sensors cannot know the state the replicas share, so somewhat "
             "above 1 is right, below 1 is overconfident), the mean NLL of the replicas "
             "under the prediction beside their own Gaussian's, and the distance of the "
             "predicted mean from the replicas' mean in true RMS spreads. Every fold and "
             "seed file pooled; ticks 1, 6 and 12 (3 s). A quarter second after the branch "
             "the replicas have barely parted (millimetres), so every ratio is large there; "
             "the later ticks are the telling ones.", ""]
    if not any(s["methods"] for s in summary.values()):
        return [*lines, "No test window ends at a tick with simulator truth (real data, or "
                "no truth file).", ""]
    for protocol, s in summary.items():
        if not s["methods"]:
            continue
        true_sd = next(iter(s["methods"].values()))["true_spread_m_median"]
        lines += [f"### {protocol}", "", f"{s['instants']} branch ticks; the replicas' RMS "
                  "spread (median over the windows) at ticks 1 / 6 / 12: "
                  + " / ".join(f"{1000 * true_sd[t]:.1f}" for t in (0, len(true_sd) // 2 - 1, -1))
                  + " mm.", "",
                  "| Method | windows | spread ratio, median [IQR], tick 1 / 6 / 12 | "
                  "recalibrated, tick 12 | replica NLL, tick 12 (recal.) | own NLL, tick 12 "
                  "| mean offset / spread, tick 12 |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for method, e in s["methods"].items():
            r = e["ratio"]
            ticks = " / ".join(f"{r['q50'][t]:.2f} [{r['q25'][t]:.2f}, {r['q75'][t]:.2f}]"
                               for t in (0, len(r["q50"]) // 2 - 1, -1))
            lines.append(f"| {label(method)} | {e['windows']} | {ticks} | "
                         f"{e['ratio_cal']['q50'][-1]:.2f} | {e['nll'][-1]:.2f} "
                         f"({e['nll_cal'][-1]:.2f}) | {e['nll_own'][-1]:.2f} | "
                         f"{e['offset_median'][-1]:.2f} |")
        lines.append("")
    return lines


def plot_replica_spread(summary: Mapping[str, Any], path: Path | str) -> None:
    """Per protocol (rows): the spread ratio per tick (median, recalibrated; band: the
    IQR as predicted) and the replica NLL per tick (recalibrated; black: the replicas' own
    Gaussian)."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    protocols = [p for p, s in summary.items() if s["methods"]]
    palette = colors()
    fig = Figure(figsize=(13, 3.8 * len(protocols)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(protocols), 2, squeeze=False))
    for (ratio_ax, nll_ax), protocol in zip(axes, protocols, strict=True):
        own = None
        for method, e in summary[protocol]["methods"].items():
            steps = np.arange(1, len(e["nll"]) + 1)
            style = {"color": palette.get(method), "ls": line_style(method)}
            ratio_ax.plot(steps, e["ratio_cal"]["q50"], marker="o", ms=3,
                          label=label(method), **style)
            ratio_ax.fill_between(steps, e["ratio"]["q25"], e["ratio"]["q75"],
                                  color=style["color"], alpha=0.08)
            nll_ax.plot(steps, e["nll_cal"], marker="o", ms=3, **style)
            own = e["nll_own"]
        nll_ax.plot(steps, own, color="k", lw=2, label="replicas' own Gaussian")
        ratio_ax.axhline(1.0, color="k", lw=0.8)
        ratio_ax.set(xlabel="prediction step", ylabel="predicted / true RMS spread",
                     yscale="log", title=f"{protocol}: spread ratio (recalibrated, median; "
                     "band: IQR as predicted)")
        nll_ax.set(xlabel="prediction step", ylabel="nats",
                   title=f"{protocol}: NLL of the replicas (recalibrated)")
        plain = FuncFormatter(lambda v, _: f"{v:g}")  # 2, not 2 x 10^0, on the log axis
        ratio_ax.yaxis.set_major_formatter(plain)
        ratio_ax.yaxis.set_minor_formatter(plain)
        nll_ax.legend(fontsize=7)
        for ax in (ratio_ax, nll_ax):
            ax.grid(alpha=0.3)
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside right center",
               fontsize=7)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
