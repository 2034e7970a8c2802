"""Paired, seed-aware verdicts between two methods (the ablation of ``ablation.md``, the
verdicts of ``uncertainty.md`` and of the adaptation report).

Windows are cut with stride 1, so neighbouring windows share 19 of 20 ticks and are far
from independent: the verdict flips or resamples whole *sessions*
(:func:`~hapticguide.evaluation.metrics.paired_sign_flip_test`,
:func:`~hapticguide.evaluation.metrics.bootstrap_mean_ci`), matched window by window
(``participant, session, start_t_ns``) within each fold, and asks the difference to exceed
twice its seed SD (how far it moves when the models are retrained).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from hapticguide.evaluation.metrics import (
    METRICS,
    VERDICT_METRIC,
    Metric,
    bootstrap_mean_ci,
    paired_sign_flip_test,
    wilcoxon_p,
)
from hapticguide.evaluation.report import ALPHA, KEY, N_BOOT, N_PERM, SEED, FoldEval, comparisons


def match_windows(a: FoldEval, b: FoldEval) -> tuple[np.ndarray, np.ndarray]:
    """Row indices into ``a`` and ``b`` of the windows both evaluated, in ``a``'s order."""
    left = a.keys.assign(_ia=np.arange(a.windows))
    right = b.keys.assign(_ib=np.arange(b.windows))
    both = left.merge(right, on=KEY, how="inner", sort=False)
    return both["_ia"].to_numpy(), both["_ib"].to_numpy()


def window_key(metric: Metric) -> str:
    """The key of :func:`compare_methods`' mean paired difference of ``metric``
    (``window_dMDE_m``)."""
    return f"window_d{metric.name}_{metric.unit}"


def seed_sd_key(metric: Metric) -> str:
    """The key of the seed SD of that difference (``seed_sd_dMDE_m``)."""
    return f"seed_sd_d{metric.name}_{metric.unit}"


def compare_methods(folds_b: Mapping[int, FoldEval], folds_a: Mapping[int, FoldEval], *,
                    seed: int = SEED, n_perm: int = N_PERM, n_boot: int = N_BOOT,
                    alpha: float = ALPHA, metric: Metric = VERDICT_METRIC) -> dict[str, Any]:
    """Paired comparison of method B against method A (differences are B - A).

    ``metric``: the per-window metric the verdict is decided on (the registry's MDE by
    default; the NLL of :data:`SPREAD_VERDICT_METRIC` for predicted Gaussians, whose keys
    are then ``window_dNLL_nats`` and ``seed_sd_dNLL_nats``).

    Over the folds both methods have, windows are matched by (participant, session,
    start_t_ns). Returns ``{"folds", "windows" (matched), "unmatched" (windows only one
    method has), "sessions" (clusters), "dMDE"/"dFDE"/"dMAE"/"dFAE": {"mean", "std"}
    (over folds of the per-fold differences on the matched windows), "window_dMDE_m"
    (mean over all matched windows of the per-window MDE difference), "ci95_low",
    "ci95_high" (session-cluster bootstrap of that mean), "p_sign_flip" (session-cluster
    sign-flip test), "p_wilcoxon" (window-level Wilcoxon),
    "seeds", "seed_sd_dMDE_m", "verdict"}``.

    Seeds: per window, each method's errors are averaged over its seeds before the test
    (:func:`seed_mean`). ``seed_sd_dMDE_m`` is the standard deviation (ddof = 1) over seeds
    of the per-window mean difference, seed ``s`` of B against seed ``s`` of A (or A's only
    file when A is deterministic): how far the difference moves when the models are
    retrained. It is 0 when neither method has seeds (deterministic), and ``None`` when a
    trained method has a single seed (not measured).

    ``verdict`` is ``"better"``/``"worse"`` (B's error lower/higher) when the sign-flip p is
    below ``alpha``, the CI excludes 0 **and** ``|window_dMDE_m|`` exceeds twice the seed
    SD; ``"undecided (1 seed)"`` when the test alone would decide but the seed SD was not
    measured; else ``"no clear difference"``.
    """
    common = sorted(set(folds_b) & set(folds_a))
    if not common:
        raise ValueError("the two methods share no fold")
    per_fold: dict[str, list[float]] = {m.name: [] for m in METRICS}
    diffs, clusters, seed_diffs = [], [], []
    matched = unmatched = 0
    n_seeds = _paired_seeds(folds_b[common[0]], folds_a[common[0]])
    for k in common:
        a, b = folds_a[k], folds_b[k]
        ia, ib = match_windows(a, b)
        if ia.size == 0:
            raise ValueError(f"fold {k}: {a.path} and {b.path} share no window")
        matched += ia.size
        unmatched += a.windows + b.windows - 2 * ia.size
        for m in METRICS:
            err_a, err_b = a.errors[m.error.key][ia], b.errors[m.error.key][ib]
            per_fold[m.name].append(m.value(err_b) - m.value(err_a))
        v, key = metric, metric.error.key
        diffs.append(v.per_window(b.errors[key][ib]) - v.per_window(a.errors[key][ia]))
        seed_diffs.append([v.per_window(b.seed_errors[key][min(s, b.seeds - 1)][ib])
                           - v.per_window(a.seed_errors[key][min(s, a.seeds - 1)][ia])
                           for s in range(n_seeds)])
        keys = a.keys.iloc[ia]
        clusters.append((f"{k}/" + keys["participant"] + "/" + keys["session"]).to_numpy())
    diff = np.concatenate(diffs)
    groups = np.concatenate(clusters).astype(str)
    lo, hi = bootstrap_mean_ci(diff, groups, n_boot=n_boot, seed=seed)
    p = paired_sign_flip_test(diff, groups, n_perm=n_perm, seed=seed)
    a0, b0 = folds_a[common[0]], folds_b[common[0]]
    if not (a0.seeded or b0.seeded):
        sd: float | None = 0.0
    elif n_seeds < 2:
        sd = None
    else:
        per_seed = [float(np.concatenate([f[s] for f in seed_diffs]).mean())
                    for s in range(n_seeds)]
        sd = float(np.std(per_seed, ddof=1))
    test = "better" if p < alpha and hi < 0 else "worse" if p < alpha and lo > 0 else None
    if test is None:
        verdict = "no clear difference"
    elif sd is None:
        verdict = "undecided (1 seed)"
    elif abs(float(diff.mean())) > 2 * sd:
        verdict = test
    else:
        verdict = "no clear difference"
    out: dict[str, Any] = {"folds": len(common), "windows": int(matched),
                           "unmatched": int(unmatched),
                           "sessions": int(np.unique(groups).size)}
    for m, vals in per_fold.items():
        out[f"d{m}"] = {"mean": float(np.mean(vals)), "std": float(np.std(vals))}
    out.update({window_key(metric): float(diff.mean()), "ci95_low": lo, "ci95_high": hi,
                "p_sign_flip": p, "p_wilcoxon": wilcoxon_p(diff), "seeds": n_seeds,
                seed_sd_key(metric): sd, "verdict": verdict})
    return out


def _paired_seeds(b: FoldEval, a: FoldEval) -> int:
    """Seeds paired in a comparison: the common count, or the count of the one that has
    several when the other has one file (a deterministic method, or a single seed)."""
    if a.seeds > 1 and b.seeds > 1 and a.seeds != b.seeds:
        raise ValueError(f"{b.protocol}: {b.method} has {b.seeds} seeds and {a.method} "
                         f"{a.seeds}: retrain them with the same train.seeds to compare")
    return max(a.seeds, b.seeds)


def ablation(evals: Mapping[str, Mapping[str, Mapping[int, FoldEval]]],
             **kwargs: Any) -> dict[str, dict[str, Any]]:
    """``{protocol: {"<B>_vs_<A>": compare_methods(B, A)}}`` for the pairs both run."""
    out: dict[str, dict[str, Any]] = {}
    for protocol in sorted(evals):
        have = evals[protocol]
        out[protocol] = {f"{b}_vs_{a}": compare_methods(have[b], have[a], **kwargs)
                         for b, a in comparisons()
                         if b in have and a in have and set(have[b]) & set(have[a])}
    return out
