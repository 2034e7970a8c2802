"""The training stage's figure: each variant's training and validation loss per epoch.

Why a figure beside the JSON metric: whether a regularization works shows in the shape of
the curves (a validation loss that turns up while the training loss keeps falling is
overfitting; two curves that stay together are not), which a best-epoch number hides.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hapticguide import registry
from hapticguide.io import atomic_path

Curve = tuple[Sequence[float], Sequence[float]]  # (train loss, val loss) per epoch


def mean_curve(curves: Sequence[Sequence[float]]) -> np.ndarray:
    """Mean over the models still training at each epoch (models stop at their own epoch)."""
    longest = max(len(c) for c in curves)
    padded = np.full((len(curves), longest), np.nan)
    for i, c in enumerate(curves):
        padded[i, : len(c)] = c
    return np.nanmean(padded, axis=0)


def plot_training_curves(title: str, curves: Mapping[str, Sequence[Curve]],
                         path: Path | str,
                         gaussian: Mapping[str, Sequence[Curve]] | None = None) -> None:
    """Two panels (training, validation loss; log scale) with one thin line per model and
    the mean of each variant (``curves``: variant -> each model's curves) as a bold line;
    with ``gaussian`` (the Gaussian-head models' curves), a second row of their NLL
    (linear scale: a log-likelihood goes below zero)."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    rows = [(curves, f"MSE of {registry.PERSON}, normalized", "log")]
    if gaussian:
        rows.append((gaussian, f"NLL of {registry.PERSON}, normalized", "linear"))
    fig = Figure(figsize=(11, 4.2 * len(rows)), constrained_layout=True)
    grid = fig.subplots(len(rows), 2, squeeze=False, sharey="row")
    for axes, (panel, what, scale) in zip(grid, rows, strict=True):
        for color, (variant, models) in zip((f"C{i}" for i in range(10)), panel.items(),
                                            strict=False):
            for ax, which in zip(axes, (0, 1), strict=True):
                for model in models:
                    ax.plot(model[which], color=color, alpha=0.15, linewidth=0.7)
                ax.plot(mean_curve([m[which] for m in models]), color=color, linewidth=2,
                        label=f"{variant} ({len(models)} models)")
        for ax, name in zip(axes, ("training", "validation"), strict=True):
            ax.set_yscale(scale)
            ax.set_xlabel("epoch")
            ax.set_title(f"{name} loss ({what})")
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("loss")
        axes[1].legend(fontsize=8)
    fig.suptitle(title)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
