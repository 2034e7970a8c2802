"""Recalibration on a new person's first sessions (``uncertainty.md``, section "unseen:
recalibrated on the person's first sessions"; ``uncertainty.json``, ``shots``).

Under ``unseen`` the split-conformal factor of every prediction file is fitted on the
fold's validation windows, which are sessions of the *training* participants: it says how
wrong the model is on people it knows, not on the new one, so the regions need not cover
what they claim for the held-out person. A robot meeting a new person can record a short
session first. This module refits the factor, per tick, on the held-out person's first
``k`` sessions (recording order; ``k`` from ``adapt.shots``) and scores the regions on the
sessions after the largest ``k``: the evaluation sessions of the ``adapt`` stage, the same
for every ``k``, and never part of any fit. The validation-fitted factor (``val``) is scored
on the same windows beside it. The model and its covariances are unchanged: only their
scale. The seed-aware verdicts of :mod:`hapticguide.evaluation.verdicts` compare each
variant's Gaussian head with its point model's residual Gaussian on NLL, per factor.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hapticguide.data.predictions import Predictions, gaussian_method
from hapticguide.evaluation.metrics import (
    INSIDE,
    NLL_E,
    SPREAD_VERDICT_METRIC,
    Metric,
    recalibrated,
    step_errors,
)
from hapticguide.evaluation.report import FoldEval, label, seed_mean, variants
from hapticguide.evaluation.uncertainty import conformal_scale
from hapticguide.evaluation.uncertainty_report import BAND, LEVEL, verdict_row
from hapticguide.evaluation.verdicts import compare_methods

PROTOCOL = "unseen"
SCORES = (NLL_E, *INSIDE.values())  #: what is scored per evaluation window and tick


def session_order(p: Predictions) -> list[str]:
    """The file's sessions by the start of their first window (recording order)."""
    first: dict[str, int] = {}
    for s, t in zip(p.session.astype(str), p.start_t_ns.astype(np.int64), strict=True):
        first[s] = min(first.get(s, t), t)
    return sorted(first, key=lambda s: (first[s], s))


def factor_names(shots: Sequence[int]) -> list[str]:
    """``val`` (the validation windows' factor), then ``k<k>`` per ``shots``."""
    return ["val", *(f"k{k}" for k in shots)]


def nll_metric(name: str) -> Metric:
    """The verdicts' NLL under factor ``name`` (keys ``NLL_nats_<name>``)."""
    return recalibrated(SPREAD_VERDICT_METRIC, f"_{name}")


def shot_eval(p: Predictions, path: Path, shots: Sequence[int]) -> tuple[FoldEval, dict[str, int]]:
    """The file's evaluation windows (the sessions after the largest ``k``) as a
    :class:`FoldEval` whose errors hold the step errors and, per factor of
    :func:`factor_names`, every score of :data:`SCORES` (``<key>_<factor>``), and the
    windows each factor was fitted on. One held-out participant per file."""
    assert p.spread is not None
    if len(set(p.participant.astype(str))) != 1:
        raise ValueError(f"{path}: windows of several participants; recalibration on a "
                         "person's first sessions needs one per fold")
    order = session_order(p)
    if max(shots) >= len(order):
        raise ValueError(f"adapt.shots: participant {p.participant[0]} has {len(order)} "
                         f"sessions with windows in {path}; k = {max(shots)} leaves none "
                         "to evaluate")
    sessions = p.session.astype(str)
    test = np.isin(sessions, order[max(shots):])
    mean, true = p.pred[..., :2], p.true[..., :2]
    factors = {"val": (p.spread.conformal, p.spread.conformal_windows)}
    for k in shots:
        fit = np.isin(sessions, order[:k])
        factors[f"k{k}"] = (conformal_scale(mean[fit], p.spread.cov[fit], true[fit], LEVEL),
                            int(fit.sum()))
    errors = {k: v[test] for k, v in step_errors(p.pred, p.true).items()}
    for name, (scale, _) in factors.items():
        cov = replace(p.spread, conformal=scale).calibrated()[test]
        errors.update({f"{e.key}_{name}": e.of(mean[test], cov, true[test]) for e in SCORES})
    keys = pd.DataFrame({"participant": p.participant[test].astype(str),
                         "session": sessions[test],
                         "start_t_ns": p.start_t_ns[test].astype(np.int64)})
    ev = FoldEval(protocol=p.protocol, method=p.method, fold=p.fold, path=path, keys=keys,
                  errors=errors, metrics={}, tick_s=float(np.median(np.diff(p.t_ns[0]))) / 1e9,
                  seeded=p.seed is not None, spread=True)
    return ev, {name: w for name, (_, w) in factors.items()}


def summarize_shots(files: Sequence[tuple[Path, Predictions]], shots: Sequence[int],
                    **kwargs: Any) -> dict[str, Any]:
    """Per ``unseen`` method with a spread and factor: coverage of the 50/90/95 % regions
    and NLL (mean over folds of the evaluation windows' seed means), the 90 % coverage per
    tick and per participant, the fewest windows a factor was fitted on; and the verdicts
    head vs residual Gaussian on NLL per factor (``kwargs`` to
    :func:`~hapticguide.evaluation.verdicts.compare_methods`). ``files``:
    :func:`~hapticguide.data.predictions.spread_predictions`."""
    per_seed: dict[str, dict[int, list[FoldEval]]] = {}
    fitted: dict[str, dict[str, list[int]]] = {}
    for path, p in files:
        if p.protocol == PROTOCOL:
            ev, windows = shot_eval(p, path, shots)
            per_seed.setdefault(p.method, {}).setdefault(p.fold, []).append(ev)
            for name, w in windows.items():
                fitted.setdefault(p.method, {}).setdefault(name, []).append(w)
    evals = {m: {k: seed_mean(evs) for k, evs in sorted(folds.items())}
             for m, folds in per_seed.items()}
    inside90 = INSIDE[LEVEL].key
    out: dict[str, Any] = {"shots": list(shots), "methods": {}, "verdicts": {}}
    for method in sorted(evals):
        folds = list(evals[method].values())
        by_factor = {}
        for name in factor_names(shots):
            people = {ev.keys["participant"].iloc[0]: float(ev.errors[f"{inside90}_{name}"].mean())
                      for ev in folds}
            by_factor[name] = {
                "fit_windows_min": min(fitted[method][name]),
                **{f"COV{round(100 * lv)}": float(np.mean(
                    [ev.errors[f"{e.key}_{name}"].mean() for ev in folds]))
                   for lv, e in INSIDE.items()},
                "NLL": float(np.mean([ev.errors[f"{NLL_E.key}_{name}"].mean() for ev in folds])),
                "coverage90_per_step": np.mean([ev.errors[f"{inside90}_{name}"].mean(0)
                                                for ev in folds], 0).tolist(),
                "coverage90_per_participant": dict(sorted(people.items()))}
        out["methods"][method] = by_factor
    for v in variants():
        g = gaussian_method(v)
        if g in evals and v in evals:
            out["verdicts"][f"{g}_vs_{v}"] = {
                name: compare_methods(evals[g], evals[v], metric=nll_metric(name), **kwargs)
                for name in factor_names(shots)}
    return out


def shots_markdown(summary: Mapping[str, Any]) -> list[str]:
    """The section's lines of ``uncertainty.md``."""
    lo, hi = BAND
    shots = summary["shots"]
    lines = [f"## {PROTOCOL}: recalibrated on the person's first sessions", "",
             "The validation windows of an unseen fold are sessions of the training "
             "participants, so their conformal factor says little about a new person. Here "
             "the factor is refitted per tick on the held-out person's first k sessions "
             f"(recording order, k in {shots}) and every factor is scored on the sessions "
             f"after the first {max(shots)} (never fitted on). *val*: the factor fitted on "
             "the validation windows, on the same windows. Mean over folds of the seeds' "
             f"mean; coverage of the 90 % region per tick: range over the ticks (outside "
             f"{lo}-{hi} in bold).", ""]
    if not summary["methods"]:
        return [*lines, f"No {PROTOCOL} prediction file with a spread.", ""]
    lines += ["| Method | factor | fit windows (min) | COV50 | COV90 | COV95 | NLL [nats] | "
              "COV90 per tick: min - max | COV90 per participant |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for method, by_factor in summary["methods"].items():
        for name, e in by_factor.items():
            steps = e["coverage90_per_step"]
            ok = lo <= min(steps) and max(steps) <= hi
            span = f"{min(steps):.3f} - {max(steps):.3f}"
            people = ", ".join(f"{q} {v:.2f}"
                               for q, v in e["coverage90_per_participant"].items())
            lines.append(f"| {label(method)} | {name} | {e['fit_windows_min']} | "
                         f"{e['COV50']:.3f} | {e['COV90']:.3f} | {e['COV95']:.3f} | "
                         f"{e['NLL']:.3f} | {span if ok else f'**{span}**'} | {people} |")
    lines += ["", "Verdicts on NLL under each factor, head vs the point model's residual "
              "Gaussian (as in the verdicts above, on the evaluation sessions):", "",
              "| B vs A, factor | Δ [95 % CI] | p | Seeds (seed SD) | Verdict |",
              "| --- | --- | --- | --- | --- |"]
    for pair, by in summary["verdicts"].items():
        b, a = pair.split("_vs_")
        for name, r in by.items():
            lines.append(verdict_row(f"{label(b)} vs {label(a)}, {name}", r, nll_metric(name)))
    return [*lines, ""]
