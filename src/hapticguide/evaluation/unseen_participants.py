"""Per-participant view of the ``unseen`` protocol: does one person drive the mean?

Under leave-one-participant-out each fold's test set is one participant, so the fold mean
in Table II is a mean over six people; with few participants one unusual person can move
it, or flip the ranking of the variants. This table shows each held-out participant's
MDE and FDE per method (seed means), and where each variant ranks for that person.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from hapticguide.data.predictions import ridge_method
from hapticguide.evaluation.report import BASELINE, R, label, variants


def methods() -> tuple[str, ...]:
    """The columns: the paper's baseline, every variant (registry order), R's ridge."""
    return (BASELINE, *variants(), ridge_method(R))


def participant_rows(unseen: Mapping[str, Mapping[int, Any]]) -> list[dict[str, Any]]:
    """One row per held-out participant: ``participant, fold, windows`` and per method
    ``<method>_MDE`` / ``<method>_FDE`` (missing methods left out), plus ``best_variant``.

    ``unseen`` maps method -> fold -> :class:`hapticguide.evaluation.report.FoldEval`.
    """
    folds = sorted({k for m in unseen.values() for k in m})
    rows = []
    for k in folds:
        have = {m: unseen[m][k] for m in methods() if m in unseen and k in unseen[m]}
        if not have:
            continue
        first = next(iter(have.values()))
        people = sorted(set(first.keys["participant"]))
        row: dict[str, Any] = {"participant": "+".join(people), "fold": k,
                               "windows": first.windows}
        for m, ev in have.items():
            row[f"{m}_MDE"] = ev.metrics["MDE"]
            row[f"{m}_FDE"] = ev.metrics["FDE"]
        scored = {v: row[f"{v}_MDE"] for v in variants() if f"{v}_MDE" in row}
        row["best_variant"] = min(scored, key=scored.get) if scored else None
        rows.append(row)
    return rows


def participants_markdown(rows: list[dict[str, Any]], labels: Mapping[str, str]) -> str:
    shown = [m for m in methods() if any(f"{m}_MDE" in r for r in rows)]
    head = " | ".join(f"{labels.get(m, m)} MDE / FDE [m]" for m in shown)
    base = f"{R}_MDE"  # the column of R, the variant every other one adds to
    lines = [
        "# Unseen participants one by one",
        "",
        "Leave one participant out: each row is the fold that holds that participant out,",
        "scored on all of their sessions (a seeded method with its seed mean). The last",
        f"columns show which variant is best for that person and how far their {label(R)} "
        "error is",
        "from the mean over participants: if one person's error is far from the others, the",
        "`unseen` mean in Table II mostly reflects that person.",
        "",
        f"| participant | windows | {head} | best variant | {label(R)} MDE / mean |",
        "| --- | --- | " + " | ".join(["---"] * len(shown)) + " | --- | --- |",
    ]
    r_mean = np.mean([r[base] for r in rows if base in r]) if any(
        base in r for r in rows) else None
    for r in rows:
        cells = [f"{r[f'{m}_MDE']:.4f} / {r[f'{m}_FDE']:.4f}" if f"{m}_MDE" in r else "—"
                 for m in shown]
        share = f"{r[base] / r_mean:.2f}" if r_mean and base in r else "—"
        best = labels.get(r["best_variant"], r["best_variant"]) if r["best_variant"] else "—"
        lines.append(f"| {r['participant']} | {r['windows']} | " + " | ".join(cells)
                     + f" | {best} | {share} |")
    if not rows:
        lines.append("| — | no `unseen` predictions | | | |")
    return "\n".join(lines) + "\n"
