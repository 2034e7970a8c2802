"""Recalibration on a new person's first sessions (``uncertainty.md``, section "unseen:
recalibrated on the person's first sessions"; ``uncertainty.json``, ``shots``).

Under ``unseen`` the split-conformal factor of every prediction file is fitted on the
fold's validation windows, which are sessions of the *training* participants: it says how
wrong the model is on people it knows, not on the new one, so the regions need not cover
what they claim for the held-out person. A robot meeting a new person can record a short
session first. This module refits the factor, per tick, on the held-out person's first
``k`` sessions (recording order; ``k`` from ``adapt.shots``) and scores the regions on the
sessions after the largest ``k``: the evaluation sessions of the ``adapt`` stage, the same
for every ``k``, and never part of any fit. The validation-fitted factor is scored on the
same windows beside it. The model and its covariances are unchanged: only their scale.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from hapticguide.data.predictions import Predictions, prediction_files, read_predictions
from hapticguide.evaluation.metrics import INSIDE, NLL_E
from hapticguide.evaluation.report import label
from hapticguide.evaluation.uncertainty import conformal_scale
from hapticguide.evaluation.uncertainty_report import BAND, LEVEL

PROTOCOL = "unseen"


def session_order(p: Predictions) -> list[str]:
    """The file's sessions by the start of their first window (recording order)."""
    first: dict[str, int] = {}
    for s, t in zip(p.session.astype(str), p.start_t_ns.astype(np.int64), strict=True):
        first[s] = min(first.get(s, t), t)
    return sorted(first, key=lambda s: (first[s], s))


def shot_scores(p: Predictions, shots: Sequence[int]) -> dict[str, dict[str, np.ndarray]]:
    """For the validation factor (``val``) and each ``k`` of ``shots`` (``k<k>``): per
    evaluation window and tick, the inside indicators of the 50/90/95 % regions and the
    NLL (:data:`~hapticguide.evaluation.metrics.INSIDE`, ``NLL_E`` keys), and ``windows``
    the factor was fitted on. One held-out participant per file."""
    assert p.spread is not None
    if len(set(p.participant.astype(str))) != 1:
        raise ValueError(f"{PROTOCOL} fold {p.fold} of {p.method}: windows of several "
                         "participants; recalibration on a person's first sessions needs one")
    order = session_order(p)
    if max(shots) >= len(order):
        raise ValueError(f"adapt.shots: participant {p.participant[0]} has {len(order)} "
                         f"sessions with windows; k = {max(shots)} leaves none to evaluate")
    sessions = p.session.astype(str)
    test = np.isin(sessions, order[max(shots):])
    mean, true = p.pred[..., :2], p.true[..., :2]
    factors = {"val": (p.spread.conformal, p.spread.conformal_windows)}
    for k in shots:
        fit = np.isin(sessions, order[:k])
        factors[f"k{k}"] = (conformal_scale(mean[fit], p.spread.cov[fit], true[fit], LEVEL),
                            int(fit.sum()))
    out = {}
    for name, (scale, windows) in factors.items():
        cov = replace(p.spread, conformal=scale).calibrated()[test]
        out[name] = {e.key: e.of(mean[test], cov, true[test])
                     for e in (NLL_E, *INSIDE.values())}
        out[name]["windows"] = np.array([windows])
    return out


def summarize_shots(predictions_dir: Path | str, shots: Sequence[int]) -> dict[str, Any]:
    """Per ``unseen`` method with a spread and factor (``val``, ``k<k>``): coverage of the
    50/90/95 % regions and NLL (mean over files of the evaluation windows' means), the 90 %
    coverage per tick and per participant, and the fewest windows a factor was fitted on."""
    files: dict[str, list[tuple[str, dict[str, dict[str, np.ndarray]]]]] = {}
    for path in prediction_files(predictions_dir):
        p = read_predictions(path)
        if p.protocol == PROTOCOL and p.spread is not None:
            files.setdefault(p.method, []).append((str(p.participant[0]),
                                                   shot_scores(p, shots)))
    inside90 = INSIDE[LEVEL].key
    out: dict[str, Any] = {"shots": list(shots), "methods": {}}
    for method, scored in sorted(files.items()):
        by_factor = {}
        for name in scored[0][1]:
            per = [(part, s[name]) for part, s in scored]
            people: dict[str, list[float]] = {}
            for part, s in per:
                people.setdefault(part, []).append(float(s[inside90].mean()))
            by_factor[name] = {
                "fit_windows_min": int(min(s["windows"][0] for _, s in per)),
                **{f"COV{round(100 * lv)}": float(np.mean([s[e.key].mean() for _, s in per]))
                   for lv, e in INSIDE.items()},
                "NLL": float(np.mean([s[NLL_E.key].mean() for _, s in per])),
                "coverage90_per_step": np.mean([s[inside90].mean(0) for _, s in per],
                                               0).tolist(),
                "coverage90_per_participant": {q: float(np.mean(v))
                                               for q, v in sorted(people.items())}}
        out["methods"][method] = by_factor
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
             "the validation windows, on the same windows. Mean over folds and seeds; "
             f"coverage of the 90 % region per tick: range over the ticks (outside {lo}-{hi} "
             "in bold).", ""]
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
    return [*lines, ""]
