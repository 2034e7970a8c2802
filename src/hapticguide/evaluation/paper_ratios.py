"""Quantities that transfer across data sets: our ratios beside the paper's.

Our absolute errors and the paper's are measured on different people (simulated sessions
by default, the paper's private recordings there), so putting them side by side compares
data sets, not methods. Ratios of one method to another on the same data, of the final
to the mean error, and of unseen to seen participants are what the method itself
determines; those are the numbers to hold next to Moon & Seo's Tables I and II.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from hapticguide.evaluation.report import BASELINE, R, label, variants

#: (quantity, numerator, denominator), each a (protocol, method, metric) of the tables.
Ratio = tuple[str, tuple[str, str, str], tuple[str, str, str]]


def ratio_definitions() -> tuple[Ratio, ...]:
    """The quantities: R against the baseline, each further variant (registry order: the
    paper's R+H, R+D, R+H+D, then any other) against R, the FDE / MDE ratios, and the same
    on unseen participants."""
    r = label(R)
    others = [v for v in variants() if v != R]
    out: list[Ratio] = [
        (f"{r} / baseline, MDE", ("seen", R, "MDE"), ("seen", BASELINE, "MDE")),
        (f"{r} / baseline, FDE", ("seen", R, "FDE"), ("seen", BASELINE, "FDE")),
        *((f"{label(v)} / {r}, MDE", ("seen", v, "MDE"), ("seen", R, "MDE")) for v in others),
        (f"FDE / MDE of {r}", ("seen", R, "FDE"), ("seen", R, "MDE")),
        ("FDE / MDE of the baseline", ("seen", BASELINE, "FDE"), ("seen", BASELINE, "MDE")),
        (f"unseen / seen, {r} MDE", ("unseen", R, "MDE"), ("seen", R, "MDE")),
        (f"unseen: {r} / baseline, MDE", ("unseen", R, "MDE"), ("unseen", BASELINE, "MDE")),
        *((f"unseen: {label(v)} / {r}, MDE", ("unseen", v, "MDE"), ("unseen", R, "MDE"))
          for v in others),
    ]
    return tuple(out)


def _ratio(values: Mapping[str, Mapping[str, Any]], num: tuple[str, str, str],
           den: tuple[str, str, str], mean: bool) -> float | None:
    def get(key: tuple[str, str, str]) -> float | None:
        protocol, method, metric = key
        entry = values.get(protocol, {}).get(method)
        if entry is None:
            return None
        return float(entry[metric]["mean"] if mean else entry[metric])

    a, b = get(num), get(den)
    return None if a is None or b is None or b == 0 else a / b


def ratios(metrics: Mapping[str, Any], paper: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One row per :func:`ratio_definitions` quantity: ours (ratio of fold means, from
    :func:`hapticguide.evaluation.report.aggregate`) and the paper's (from its tables)."""
    return [{"quantity": q, "ours": _ratio(metrics, num, den, mean=True),
             "paper": _ratio(paper, num, den, mean=False)}
            for q, num, den in ratio_definitions()]


def ratios_markdown(rows: list[dict[str, Any]], source_note: str) -> str:
    def cell(v: float | None) -> str:
        return "—" if v is None or not math.isfinite(v) else f"{v:.3f}"

    lines = [
        "# Ratios beside the paper",
        "",
        f"Absolute errors depend on the people measured (ours: {source_note}); these ratios",
        "depend on the method. Ours: ratio of the fold means in `metrics.json` (a seeded",
        "method with its seed mean); the paper's: from its Tables I and II (its Table II",
        "repeats the baseline of Table I). —: a method was not run.",
        "",
        "| quantity | ours | paper |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {r['quantity']} | {cell(r['ours'])} | {cell(r['paper'])} |" for r in rows]
    return "\n".join(lines) + "\n"
