"""``<adapt.report_dir>/<variant>.md`` / ``.json`` / ``.png``: what adaptation bought.

Computed from the adapt stage's prediction files alone, with the report stage's functions
(:func:`hapticguide.evaluation.report.evaluate_predictions`,
:func:`~hapticguide.evaluation.verdicts.compare_methods`),
so seeds count the same way: per window, errors are averaged over the seeds first.

* **MDE / FDE** per (method, k): the mean over all evaluation windows of every held-out
  participant, with a session-cluster bootstrap 95 % CI.
* **Δ vs none**: the paired comparison with the unadapted model (session-level sign-flip
  test, bootstrap CI, seed SD of Δ, the report's verdict rule).
* **Gap closure** ``(none - adapted) / (none - seen)`` of the window-mean MDE, with a
  session-cluster bootstrap 95 % CI (the three methods resampled together, by session): 1
  closes the whole gap to a model that has seen other sessions of the person, 0 none of
  it, below 0 is worse than not adapting.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hapticguide.evaluation.metrics import bootstrap_mean_ci
from hapticguide.evaluation.plots import log2_axis, paired_errorbar
from hapticguide.evaluation.report import N_BOOT, SEED, FoldEval, colors, evaluate_predictions
from hapticguide.evaluation.verdicts import compare_methods
from hapticguide.io import atomic_path, atomic_write_text

METHOD_LABELS = {"none": "none (unadapted)", "finetune_head": "fine-tune head",
                 "finetune_last": "fine-tune last cell + head",
                 "finetune_all": "fine-tune all weights",
                 "reptile": "Reptile start + fine-tune all", "seen": "seen (upper reference)"}


def _pooled(folds: Mapping[int, FoldEval]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-window MDE and FDE (seed means) of all folds, and each window's session."""
    keys = sorted(folds)
    mde = np.concatenate([folds[k].de.mean(axis=1) for k in keys])
    fde = np.concatenate([folds[k].de[:, -1] for k in keys])
    groups = np.concatenate([(f"{k}/" + folds[k].keys["participant"] + "/"
                              + folds[k].keys["session"]).to_numpy() for k in keys])
    return mde, fde, groups.astype(str)


def gap_closure(none: np.ndarray, adapted: np.ndarray, seen: np.ndarray, groups: np.ndarray,
                *, n_boot: int = N_BOOT, seed: int = SEED
                ) -> tuple[float | None, float | None, float | None]:
    """``(none - adapted) / (none - seen)`` of window means, and its session-bootstrap CI.

    ``None`` where there is no gap to close (the unadapted model is no worse than seen,
    overall or in every bootstrap draw)."""
    def ratio(idx: np.ndarray) -> float:
        gap = none[idx].mean() - seen[idx].mean()
        return float((none[idx].mean() - adapted[idx].mean()) / gap) if gap > 0 else np.nan

    value: float | None = ratio(np.arange(len(none)))
    clusters = {g: np.flatnonzero(groups == g) for g in np.unique(groups)}
    names = list(clusters)
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(n_boot):
        pick = rng.integers(len(names), size=len(names))
        draws.append(ratio(np.concatenate([clusters[names[i]] for i in pick])))
    draws = np.asarray(draws)
    draws = draws[np.isfinite(draws)]
    value = value if value is not None and np.isfinite(value) else None
    if draws.size == 0:
        return value, None, None
    return value, float(np.quantile(draws, 0.025)), float(np.quantile(draws, 0.975))


def summarize_adaptation(root: Path | str, variants: list[str], shots: list[int],
                         methods: list[str]) -> dict[str, Any]:
    """Every row of the report, as the DVC metric ``reports/adaptation.json`` holds it."""
    evals = evaluate_predictions(root).get("unseen", {})
    out: dict[str, Any] = {}
    for v in variants:
        need = [f"{v}-none", f"{v}-seen"] + [f"{v}-{m}-k{k}" for m in methods for k in shots]
        missing = [n for n in need if n not in evals]
        if missing:
            raise ValueError(f"{root}: no adaptation predictions for {missing} (rerun the "
                             "adapt stage)")
        none_mde, _, groups = _pooled(evals[f"{v}-none"])
        seen_mde, _, seen_groups = _pooled(evals[f"{v}-seen"])
        if not np.array_equal(groups, seen_groups):
            raise ValueError(f"{v}: the seen reference scored other windows than none")
        rows = []
        for method, k in [("none", None), ("seen", None)] + [(m, k) for k in shots
                                                             for m in methods]:
            name = f"{v}-{method}" if k is None else f"{v}-{method}-k{k}"
            folds = evals[name]
            mde, fde, g = _pooled(folds)
            if not np.array_equal(g, groups):
                raise ValueError(f"{name}: scored other windows than {v}-none")
            row: dict[str, Any] = {
                "variant": v, "method": method, "k": k, "windows": int(mde.size),
                "sessions": int(np.unique(g).size), "participants": len(folds),
                "MDE": float(mde.mean()), "FDE": float(fde.mean()),
                "MDE_ci95": list(bootstrap_mean_ci(mde, g, n_boot=N_BOOT, seed=SEED)),
                "FDE_ci95": list(bootstrap_mean_ci(fde, g, n_boot=N_BOOT, seed=SEED)),
                "MDE_per_participant": {str(f.keys["participant"].iloc[0]): f.metrics["MDE"]
                                        for f in folds.values()}}
            if method not in ("none", "seen"):
                c = compare_methods(folds, evals[f"{v}-none"])
                row["vs_none"] = {key: c[key] for key in (
                    "window_dMDE_m", "ci95_low", "ci95_high", "p_sign_flip", "seed_sd_dMDE_m",
                    "verdict")}
                g_val, lo, hi = gap_closure(none_mde, mde, seen_mde, groups)
                row["gap_closure"] = {"value": g_val, "ci95_low": lo, "ci95_high": hi}
            rows.append(row)
        out[v] = rows
    return out


def _mm(x: float) -> str:
    return f"{x * 1000:.1f}"


def _num(x: float | None) -> str:
    return "—" if x is None else f"{x:.2f}"


def adaptation_markdown(summary: Mapping[str, Any], figure: str) -> str:
    lines = ["# Few-shot adaptation to a new participant (unseen protocol)", "",
             "Each held-out participant's first k sessions (recording order) adapt the "
             "unseen model; the sessions after the largest k are the evaluation set, the "
             "same for every row. MDE / FDE: mean over all evaluation windows (seed means), "
             "session-bootstrap 95 % CI in brackets. Δ vs none: paired, session-level "
             "sign-flip p; verdict by the report's rule (p < 0.05, CI excluding 0, |Δ| "
             "over twice the seed SD). Gap closure: (none - adapted) / (none - seen), "
             "session-bootstrap CI. `seen`: the seen protocol's models on the same windows "
             "(they trained on other sessions of the same person).", ""]
    for v, rows in summary.items():
        lines += [f"## {v}", "",
                  "| method | k | MDE [mm] | FDE [mm] | Δ MDE vs none [mm] | p | seed SD [mm] "
                  "| verdict | gap closure |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in rows:
            mde = f"{_mm(r['MDE'])} [{_mm(r['MDE_ci95'][0])}, {_mm(r['MDE_ci95'][1])}]"
            fde = f"{_mm(r['FDE'])} [{_mm(r['FDE_ci95'][0])}, {_mm(r['FDE_ci95'][1])}]"
            if "vs_none" in r:
                c, gc = r["vs_none"], r["gap_closure"]
                sd = "—" if c["seed_sd_dMDE_m"] is None else f"{c['seed_sd_dMDE_m'] * 1000:.2f}"
                gap = ("— (no gap)" if gc["value"] is None else f"{gc['value']:.2f} "
                       f"[{_num(gc['ci95_low'])}, {_num(gc['ci95_high'])}]")
                rest = (f"{c['window_dMDE_m'] * 1000:+.2f} [{c['ci95_low'] * 1000:+.2f}, "
                        f"{c['ci95_high'] * 1000:+.2f}] | {c['p_sign_flip']:.2g} | {sd} | "
                        f"{c['verdict']} | {gap}")
            else:
                rest = "— | — | — | — | —"
            k = "—" if r["k"] is None else str(r["k"])
            lines.append(f"| {METHOD_LABELS.get(r['method'], r['method'])} | {k} | {mde} | "
                         f"{fde} | {rest} |")
        lines += ["", "Per participant (MDE [mm]):", "",
                  "| method | k | " + " | ".join(rows[0]["MDE_per_participant"]) + " |",
                  "| --- | --- |" + " --- |" * len(rows[0]["MDE_per_participant"])]
        for r in rows:
            k = "—" if r["k"] is None else str(r["k"])
            lines.append(f"| {METHOD_LABELS.get(r['method'], r['method'])} | {k} | "
                         + " | ".join(_mm(x) for x in r["MDE_per_participant"].values()) + " |")
        lines.append("")
    lines += [f"![MDE against k]({figure})", ""]
    return "\n".join(lines)


def plot_adaptation(summary: Mapping[str, Any], shots: list[int], path: Path) -> None:
    """Left: MDE against k (session-bootstrap CIs). Right: the paired difference to the
    unadapted model (its CI), against the full gap to the seen reference."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    variants = list(summary)
    fig = Figure(figsize=(11, 4 * len(variants)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(variants), 2))
    variant_colors = colors()
    palette = {"finetune_head": "tab:orange", "finetune_last": "tab:purple",
               "finetune_all": "tab:green", "reptile": "tab:brown"}
    for (ax, dax), v in zip(axes, variants, strict=True):
        rows = summary[v]
        ref = {r["method"]: r for r in rows if r["k"] is None}
        color = variant_colors.get(v, "tab:blue")
        for name, style in (("none", "--"), ("seen", ":")):
            ax.axhline(ref[name]["MDE"] * 1000, ls=style, color=color,
                       label=METHOD_LABELS[name])
        dax.axhline(0, ls="--", color=color, label=METHOD_LABELS["none"])
        dax.axhline((ref["seen"]["MDE"] - ref["none"]["MDE"]) * 1000, ls=":", color=color,
                    label="seen - none (the whole gap)")
        methods = list(dict.fromkeys(r["method"] for r in rows if r["k"] is not None))
        for i, method in enumerate(methods):
            mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r["k"])
            x = np.array([r["k"] for r in mine]) * (1 + 0.03 * (i - (len(methods) - 1) / 2))
            y = np.array([r["MDE"] for r in mine]) * 1000
            lo, hi = (np.array([r["MDE_ci95"][j] for r in mine]) * 1000 for j in (0, 1))
            ax.errorbar(x, y, yerr=[y - lo, hi - y], marker="o", capsize=3,
                        label=METHOD_LABELS[method], color=palette.get(method))
            paired_errorbar(dax, x, [r["vs_none"] for r in mine], label=METHOD_LABELS[method],
                            color=palette.get(method))
        for a, what in ((ax, "MDE [mm], session-bootstrap 95 % CI"),
                        (dax, "MDE - unadapted [mm], paired 95 % CI")):
            log2_axis(a, shots, "adaptation sessions k", what, legend_size=7)
        ax.set_title(f"{v}: evaluation sessions of the held-out participants")
        dax.set_title(f"{v}: gain over not adapting (below 0: better)")
    fig.savefig(path, dpi=120, format="png")


def write_adaptation_report(summary: Mapping[str, Any], out_dir: Path, variant: str,
                            shots: list[int]) -> list[Path]:
    """``<variant>.json`` (DVC metric), ``.md`` and ``.png`` under ``out_dir``. Nothing in
    them depends on timing, so a rerun reproduces them byte for byte."""
    js, md, png = (out_dir / f"{variant}{ext}" for ext in (".json", ".md", ".png"))
    atomic_write_text(js, json.dumps(summary, indent=2) + "\n")
    atomic_write_text(md, adaptation_markdown(summary, png.name))
    with atomic_path(png) as tmp:
        plot_adaptation(summary, shots, tmp)
    return [js, md, png]
