"""Figure pieces the reports share: a log-2 size axis and paired differences with CIs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def log2_axis(ax: Any, ticks: Sequence[int], xlabel: str, ylabel: str,
              legend_size: int = 8) -> None:
    """Sizes or session counts that double: log-2 x axis labelled at ``ticks``."""
    ax.set_xscale("log", base=2)
    ax.set_xticks(list(ticks))
    ax.get_xaxis().set_major_formatter("{x:.0f}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size)


def paired_errorbar(ax: Any, x: Sequence[float], comparisons: Sequence[Mapping[str, Any]],
                    **style: Any) -> None:
    """:func:`hapticguide.evaluation.verdicts.compare_methods` results against ``x``: the mean
    per-window MDE difference in mm with its bootstrap 95 % CI."""
    d, lo, hi = (np.array([c[key] for c in comparisons]) * 1000
                 for key in ("window_dMDE_m", "ci95_low", "ci95_high"))
    ax.errorbar(x, d, yerr=[d - lo, hi - d], marker="o", capsize=3, **style)
