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

#: (quantity, numerator, denominator), each a (protocol, method, metric) of the tables.
RATIOS: tuple[tuple[str, tuple[str, str, str], tuple[str, str, str]], ...] = (
    ("R / baseline, MDE", ("seen", "R", "MDE"), ("seen", "delayed_robot", "MDE")),
    ("R / baseline, FDE", ("seen", "R", "FDE"), ("seen", "delayed_robot", "FDE")),
    ("R+H / R, MDE", ("seen", "RH", "MDE"), ("seen", "R", "MDE")),
    ("R+D / R, MDE", ("seen", "RD", "MDE"), ("seen", "R", "MDE")),
    ("R+H+D / R, MDE", ("seen", "RHD", "MDE"), ("seen", "R", "MDE")),
    ("FDE / MDE of R", ("seen", "R", "FDE"), ("seen", "R", "MDE")),
    ("FDE / MDE of the baseline", ("seen", "delayed_robot", "FDE"),
     ("seen", "delayed_robot", "MDE")),
    ("unseen / seen, R MDE", ("unseen", "R", "MDE"), ("seen", "R", "MDE")),
    ("unseen: R / baseline, MDE", ("unseen", "R", "MDE"), ("unseen", "delayed_robot", "MDE")),
    ("unseen: R+H / R, MDE", ("unseen", "RH", "MDE"), ("unseen", "R", "MDE")),
    ("unseen: R+D / R, MDE", ("unseen", "RD", "MDE"), ("unseen", "R", "MDE")),
    ("unseen: R+H+D / R, MDE", ("unseen", "RHD", "MDE"), ("unseen", "R", "MDE")),
)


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
    """One row per :data:`RATIOS` quantity: ours (ratio of fold means, from
    :func:`hapticguide.evaluation.report.aggregate`) and the paper's (from its tables)."""
    return [{"quantity": q, "ours": _ratio(metrics, num, den, mean=True),
             "paper": _ratio(paper, num, den, mean=False)} for q, num, den in RATIOS]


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
