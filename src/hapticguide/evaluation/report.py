"""Report stage: the paper's tables, the modality ablation, horizon curves and Fig. 5 analogues.

Everything here is computed from the prediction files alone
(``<train.predictions_dir>/<protocol>/<method>/fold-<k>[-seed-<s>].parquet``,
:func:`hapticguide.data.predictions.read_predictions`) with the same metric functions the
training and baseline stages log (:func:`hapticguide.evaluation.metrics.summarize`), so
the report, the
MLflow runs and ``dvc metrics show`` agree by construction. Only the trajectory figures read
the window shards, for the observed part of the person's path and the robot's path.

Outputs (``out_dir``, default ``reports/``):

``metrics.json`` (DVC metric)
    ``{protocol: {method: {"MDE": {"mean", "std"}, "FDE": ..., "MAE": ..., "FAE": ...,
    "folds": int, "windows": int, "seeds": int}}, "ablation": {protocol: {"<B>_vs_<A>":
    {...}}}, "ratios": [...]}``; each metric also has ``seed_sd`` (:func:`seed_sd`).
    Methods are the ids of the prediction folders (``delayed_robot``, ``R``, ``RH``, ``RD``,
    ``RHD``, ``const_velocity``, ``const_relative``); MDE/FDE in metres, MAE/FAE in degrees;
    ``mean``/``std`` over folds of the per-fold values (``std`` with ``ddof=0``, as the MLflow
    parent runs); ``windows`` is the total over folds. A method trained with several seeds
    counts each fold once with its *seed mean*: per window, the errors are averaged over
    the seeds (so a fold's MDE is the mean of its seeds' MDEs); ``seeds`` is the number of
    seeds per fold. Ablation entries: see :func:`hapticguide.evaluation.verdicts.compare_methods`.
``metrics_per_fold.csv``
    One row per prediction file: ``protocol, method, fold, windows, MDE, FDE, MAE, FAE``.
``table1.md`` / ``table2.md``
    Our Table I (``seen``) / Table II (``unseen``) in the paper's layout (rows Baseline, R,
    R+H, R+D, R+H+D, then our extra baselines; ``mean ± std`` over folds, best per column in
    bold, "—" for a method that has no prediction files), followed by the paper's own numbers.
``ablation.md``
    Each variant vs R, R+H+D vs R+H (and R vs the paper's baseline): per-fold paired
    differences, a session-clustered sign-flip permutation test and bootstrap 95 % CI on
    per-window mean displacement error, and a window-level Wilcoxon signed-rank test.
``ratios.md``
    The quantities that transfer across data sets (R / baseline, R+H / R, FDE / MDE,
    unseen / seen, ...) beside the paper's (:mod:`hapticguide.evaluation.paper_ratios`); also under
    ``"ratios"`` in ``metrics.json``.
``unseen_participants.md``
    Each held-out participant's MDE / FDE per method
    (:mod:`hapticguide.evaluation.unseen_participants`).
``sim_calibration.md``
    The simulator's model-free calibration figures (``calibration.report_json``, written by
    the simulate stage) with the linear probes: the ridge of each variant against the ridge
    of R (:func:`hapticguide.sim.calibration.calibration_markdown`). Skipped, with a note,
    when the figures file is absent.
``plots/horizon_<protocol>.csv``
    Long format, one row per (method, step): ``method, step, DE_m, AE_deg, DE_m_std,
    AE_deg_std, DE_m_seed_sd, label`` (mean and std over folds of each fold's per-step mean
    error; the mean of a method's ``DE_m`` over steps is its MDE in the table, the last step
    its FDE; ``DE_m_seed_sd``: see :func:`horizon_frame`).
``plots/horizon_<protocol>_DE_m.csv`` / ``plots/horizon_<protocol>_AE_deg.csv``
    The same curves wide (``step`` plus one column per method, named by :func:`plot_names`),
    which DVC's stock ``linear`` template draws as one line per method. Every method of
    :func:`method_order` has a column; one that was not run is empty.
``plots/horizon_<protocol>.png``, ``plots/trajectories_<protocol>.png``
    Per-horizon error curves; Fig. 5 analogue (a few seeded test windows, world frame; a
    method with several seeds is drawn with its first seed's predictions).

**Statistics (our addition; the paper reports fold means only).** Windows are cut with
stride 1, so neighbouring windows of a session share 19 of 20 ticks and are far from
independent; a test that treats windows as independent (the Wilcoxon column) overstates
significance. The verdict therefore uses the sign-flip test and bootstrap that flip or
resample whole *sessions* (all windows of a session together), matched window by window
(``participant, session, start_t_ns``) within each fold.

Beside this module: the verdicts (:mod:`hapticguide.evaluation.verdicts`), the horizon and
trajectory figures (:mod:`hapticguide.evaluation.report_figures`), the predicted Gaussians
(:mod:`hapticguide.evaluation.uncertainty_report`, :mod:`~hapticguide.evaluation.shot_calibration`,
:mod:`~hapticguide.evaluation.replica_spread`), the paper ratios and the unseen
participants' table.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hapticguide import registry
from hapticguide.data.predictions import (
    GAUSSIAN_PREFIX,
    RIDGE_PREFIX,
    Predictions,
    gaussian_method,
    prediction_files,
    prediction_path,
    read_predictions,
    ridge_method,
)
from hapticguide.evaluation.metrics import (
    DE,
    METRIC_NAMES,
    METRICS,
    VERDICT_METRIC,
    Metric,
    metrics_of,
    spread_scores,
    step_errors,
)

__all__ = [
    "PAPER_TABLES",
    "FoldEval",
    "aggregate",
    "colors",
    "comparisons",
    "evaluate_predictions",
    "format_table",
    "label",
    "labels",
    "method_order",
    "plot_names",
    "seed_sd",
    "variants",
]

#: The paper's four variants (Moon & Seo's Tables I and II, Fig. 5), named by the registry.
R, RH, RD, RHD = (registry.Variant(m).name for m in (
    (), (registry.HAPTIC,), (registry.DEPTH,), (registry.HAPTIC, registry.DEPTH)))
BASELINE = "delayed_robot"  #: the paper's baseline
EXTRA_BASELINES = ("const_velocity", "const_relative")  #: our extra baselines
def variants() -> tuple[str, ...]:
    """The variants of the declared modalities (:func:`hapticguide.registry.variants`),
    in registry order: the paper's R, R+H, R+D, R+H+D, then any further modality's."""
    return tuple(v.name for v in registry.variants())


def method_order() -> tuple[str, ...]:
    """Rows of the tables, in the paper's order, then ours: each variant with the Gaussian
    head, the ridge of each variant's inputs and the extra baselines."""
    vs = variants()
    return (BASELINE, *vs, *(gaussian_method(v) for v in vs), *(ridge_method(v) for v in vs),
            *EXTRA_BASELINES)


def labels() -> dict[str, str]:
    """Display name of every method of :func:`method_order`."""
    vs = registry.variants()
    return {BASELINE: "Baseline (delayed robot)", **{v.name: v.label for v in vs},
            **{gaussian_method(v.name): f"{v.label} Gaussian" for v in vs},
            **{ridge_method(v.name): f"Ridge ({v.label} inputs)" for v in vs},
            "const_velocity": "Constant velocity",
            "const_relative": "Constant robot-relative pose"}


def plot_names() -> dict[str, str]:
    """Column names of the wide horizon CSVs (short, no spaces: they are DVC plot fields)."""
    vs = registry.variants()
    return {BASELINE: "Baseline", **{v.name: v.label for v in vs},
            **{gaussian_method(v.name): f"{GAUSSIAN_PREFIX}{v.label}" for v in vs},
            **{ridge_method(v.name): f"{RIDGE_PREFIX}{v.label}" for v in vs},
            **{m: m for m in EXTRA_BASELINES}}


#: One colour per method in every figure (a ridge or a Gaussian head: its variant's
#: colour, drawn dashed or dotted).
PAPER_COLORS = {BASELINE: "tab:red", R: "tab:blue", RH: "tab:orange", RD: "tab:purple",
                RHD: "tab:green", "const_velocity": "tab:brown", "const_relative": "tab:gray"}
#: Colours of the variants the paper does not have, in registry order (cycled).
FALLBACK_COLORS = ("tab:pink", "tab:olive", "tab:cyan", "navy", "gold", "teal", "maroon",
                   "lime")


def line_style(method: str) -> str:
    """Dashed for a ridge, dotted for a Gaussian head, solid otherwise."""
    return ("--" if method.startswith(RIDGE_PREFIX)
            else ":" if method.startswith(GAUSSIAN_PREFIX) else "-")


def colors() -> dict[str, str]:
    """:data:`PAPER_COLORS`, a :data:`FALLBACK_COLORS` colour for each further variant, and
    each variant's colour for its ridge and its Gaussian head."""
    out = dict(PAPER_COLORS)
    others = [v for v in variants() if v not in out]
    out.update({v: FALLBACK_COLORS[i % len(FALLBACK_COLORS)] for i, v in enumerate(others)})
    out.update({ridge_method(v): out[v] for v in variants()})
    out.update({gaussian_method(v): out[v] for v in variants()})
    return out


#: The paper's Fig. 5 shows its baseline, R and R+H+D.


def comparisons() -> tuple[tuple[str, str], ...]:
    """(B, A) pairs of the ablation: each variant against R, depth on top of haptics (R+H+D
    against R+H: does D help when H is there?), R against the paper's baseline, and each
    GRU variant against the ridge of the same inputs; then the linear probes of the data
    (does a modality help a linear model?): each variant's ridge against R's, and R+H+D's
    against R+H's."""
    vs = variants()
    return (*((v, R) for v in vs if v != R), (RHD, RH), (R, BASELINE),
            *((v, ridge_method(v)) for v in vs),
            *((ridge_method(v), ridge_method(R)) for v in vs if v != R),
            (ridge_method(RHD), ridge_method(RH)))


TABLES = {"seen": ("table1.md", "Table I", "seen participants: folds split by session"),
          "unseen": ("table2.md", "Table II",
                     "unseen participants: leave one participant out")}

#: The paper's Tables I and II (Moon & Seo), measured on its private recordings.
PAPER_TABLES: dict[str, dict[str, dict[str, float]]] = {
    "seen": {
        BASELINE: {"MDE": 0.0813, "FDE": 0.0963, "MAE": 7.543, "FAE": 8.978},
        R: {"MDE": 0.0434, "FDE": 0.0599, "MAE": 4.282, "FAE": 5.977},
        RH: {"MDE": 0.0423, "FDE": 0.0584, "MAE": 4.123, "FAE": 5.719},
        RD: {"MDE": 0.0420, "FDE": 0.0574, "MAE": 4.112, "FAE": 5.685},
        RHD: {"MDE": 0.0418, "FDE": 0.0578, "MAE": 4.099, "FAE": 5.714},
    },
    "unseen": {
        BASELINE: {"MDE": 0.0813, "FDE": 0.0963, "MAE": 7.543, "FAE": 8.978},
        R: {"MDE": 0.0498, "FDE": 0.0698, "MAE": 4.908, "FAE": 6.855},
        RH: {"MDE": 0.0493, "FDE": 0.0700, "MAE": 4.936, "FAE": 7.054},
        RD: {"MDE": 0.0508, "FDE": 0.0720, "MAE": 4.989, "FAE": 6.999},
        RHD: {"MDE": 0.0506, "FDE": 0.0721, "MAE": 4.907, "FAE": 6.999},
    },
}

#: Fixed settings of the statistics and figures (seeded: the report is reproducible).
SEED = 0
N_PERM = 10_000
N_BOOT = 2_000
ALPHA = 0.05
KEY = ["participant", "session", "start_t_ns"]
#: Keys of ``metrics.json`` beside the protocols.
SUMMARY_KEYS = ("ablation", "ratios")


# --------------------------------------------------------------------------------------
# reading and scoring the prediction files
# --------------------------------------------------------------------------------------


@dataclass
class FoldEval:
    """Errors of one method on one fold, from one prediction file."""

    protocol: str
    method: str
    fold: int
    path: Path
    keys: pd.DataFrame  # participant, session, start_t_ns per window (file order)
    errors: dict[str, np.ndarray]  # (n, steps) per StepError key (metrics.STEP_ERRORS)
    metrics: dict[str, float]  # metrics_of() the file (the seed mean: see seed_mean)
    tick_s: float  # time step of the predicted ticks, s
    seeded: bool = False  # a trained model's file (metadata ``seed``): seed-to-seed noise
    seeds: int = 1  # training seeds averaged (path: the first seed's file)
    #: (seeds, n, steps) per-seed errors of every key of ``errors``
    seed_errors: dict[str, np.ndarray] = field(default_factory=dict)
    seed_metrics: tuple[dict[str, float], ...] = ()  # metrics_of() each seed's file
    spread: bool = False  # the file has a predicted Gaussian (its scores are in errors)
    conformal_windows: int = 0  # validation windows its conformal factor saw (fewest seed)

    def __post_init__(self) -> None:
        if not self.seed_errors:
            self.seed_errors = {k: v[None] for k, v in self.errors.items()}
        if not self.seed_metrics:
            self.seed_metrics = (self.metrics,)

    @property
    def seed_de(self) -> np.ndarray:
        """``(seeds, n, steps)`` displacement errors of each seed's file [m]."""
        return self.seed_errors[DE.key]

    @property
    def de(self) -> np.ndarray:
        """``(n, steps)`` displacement errors [m]: the verdicts', horizon bands' and
        trajectory choice's error."""
        return self.errors[DE.key]

    @property
    def windows(self) -> int:
        return int(self.de.shape[0])


def method_rank(method: str) -> tuple[int, str]:
    """Sort key: the paper's order, then any other method alphabetically."""
    order = method_order()
    return (order.index(method) if method in order else len(order), method)


def label(method: str) -> str:
    return labels().get(method, method)


def evaluate_file(path: Path) -> FoldEval:
    """Read one prediction file and score it; the path must agree with its metadata."""
    p = read_predictions(path)
    where = (path.parent.parent.name, path.parent.name, path.name)
    expected = prediction_path(".", p.protocol, p.method, p.fold, p.seed)
    if where != (p.protocol, p.method, expected.name):
        raise ValueError(f"{path}: metadata says protocol {p.protocol!r}, method "
                         f"{p.method!r}, fold {p.fold}, seed {p.seed}, which disagrees with "
                         "its path")
    if len(p.start_t_ns) == 0:
        raise ValueError(f"{path}: no windows")
    if not (np.isfinite(p.pred).all() and np.isfinite(p.true).all()):
        raise ValueError(f"{path}: non-finite predicted or true poses")
    keys = pd.DataFrame({"participant": p.participant.astype(str),
                         "session": p.session.astype(str),
                         "start_t_ns": p.start_t_ns.astype(np.int64)})
    if keys.duplicated().any():
        raise ValueError(f"{path}: a window (participant, session, start_t_ns) appears twice")
    dt = np.diff(p.t_ns, axis=1)
    tick_s = float(np.median(dt)) / 1e9 if dt.size else math.nan
    errors = step_errors(p.pred, p.true)
    metrics = metrics_of(errors)
    if p.spread is not None:
        spread_errors, spread_metrics = spread_scores(p.pred, p.true, p.spread)
        errors.update(spread_errors)
        metrics.update(spread_metrics)
    return FoldEval(protocol=p.protocol, method=p.method, fold=p.fold, path=path, keys=keys,
                    errors=errors, metrics=metrics, tick_s=tick_s,
                    seeded=p.seed is not None, spread=p.spread is not None,
                    conformal_windows=0 if p.spread is None else p.spread.conformal_windows)


def seed_mean(evs: Sequence[FoldEval]) -> FoldEval:
    """One method's fold over its seeds: per-window errors and metrics averaged.

    The seeds must have scored exactly the same windows, else the mean would mix sets.
    """
    first = evs[0]
    for ev in evs[1:]:
        if not ev.keys.equals(first.keys) or ev.de.shape != first.de.shape:
            raise ValueError(f"{first.protocol} {first.method} fold {first.fold}: "
                             f"{ev.path.name} and {first.path.name} score different windows "
                             "(rerun the train stage)")
    if len(evs) == 1:
        return first
    return FoldEval(protocol=first.protocol, method=first.method, fold=first.fold,
                    path=first.path, keys=first.keys,
                    errors={k: np.mean([ev.errors[k] for ev in evs], axis=0)
                            for k in first.errors},
                    metrics={m: float(np.mean([ev.metrics[m] for ev in evs]))
                             for m in first.metrics},
                    tick_s=first.tick_s, seeded=first.seeded, seeds=len(evs),
                    seed_errors={k: np.stack([ev.errors[k] for ev in evs])
                                 for k in first.errors},
                    seed_metrics=tuple(ev.metrics for ev in evs), spread=first.spread,
                    conformal_windows=min(ev.conformal_windows for ev in evs))


def spread_predictions(root: Path | str) -> list[tuple[Path, Predictions]]:
    """Every prediction file under ``root`` whose predictions carry a spread, read once for
    the report's sections that score the Gaussians themselves (shots, replicas)."""
    read = [(f, read_predictions(f)) for f in prediction_files(root)]
    return [(f, p) for f, p in read if p.spread is not None]


def evaluate_predictions(root: Path | str) -> dict[str, dict[str, dict[int, FoldEval]]]:
    """``{protocol: {method: {fold: FoldEval}}}`` of every prediction file under ``root``;
    a fold with several seed files is their :func:`seed_mean`. Every fold of a method must
    have the same number of seeds."""
    files = prediction_files(root)
    if not files:
        raise ValueError(f"no prediction files (<protocol>/<method>/fold-<k>.parquet) "
                         f"under {root}: run the train and baselines stages first")
    per_seed: dict[str, dict[str, dict[int, list[FoldEval]]]] = {}
    steps: dict[str, tuple[int, Path]] = {}
    for f in files:
        ev = evaluate_file(f)
        n_steps = ev.de.shape[1]
        first = steps.setdefault(ev.protocol, (n_steps, f))
        if first[0] != n_steps:
            raise ValueError(f"{f} predicts {n_steps} steps but {first[1]} predicts "
                             f"{first[0]}: prediction files of one protocol must share the "
                             "window settings (rerun the stale stage)")
        per_seed.setdefault(ev.protocol, {}).setdefault(ev.method, {}).setdefault(
            ev.fold, []).append(ev)
    out: dict[str, dict[str, dict[int, FoldEval]]] = {}
    for protocol, methods in per_seed.items():
        for method, folds in methods.items():
            counts = {k: len(evs) for k, evs in folds.items()}
            if len(set(counts.values())) > 1:
                raise ValueError(f"{protocol} {method}: folds have different numbers of "
                                 f"seed files {counts} (a seed missing for some folds; "
                                 "rerun the train stage)")
            out.setdefault(protocol, {})[method] = {k: seed_mean(evs)
                                                    for k, evs in sorted(folds.items())}
    return out


def aggregate(evals: Mapping[str, Mapping[str, Mapping[int, FoldEval]]]) -> dict[str, Any]:
    """Fold mean and std (ddof=0) of each metric, folds and windows per (protocol, method)."""
    out: dict[str, Any] = {}
    for protocol in sorted(evals):
        out[protocol] = {}
        for method in sorted(evals[protocol], key=method_rank):
            folds = evals[protocol][method]
            entry: dict[str, Any] = {}
            for m in METRIC_NAMES:
                vals = np.array([folds[k].metrics[m] for k in sorted(folds)])
                entry[m] = {"mean": float(vals.mean()), "std": float(vals.std()),
                            "seed_sd": seed_sd(folds.values(), m)}
            entry["folds"] = len(folds)
            entry["seeds"] = next(iter(folds.values())).seeds
            entry["windows"] = int(sum(ev.windows for ev in folds.values()))
            out[protocol][method] = entry
    return out


def seed_spread(folds: Iterable[FoldEval],
                per_seed: Callable[[FoldEval], np.ndarray]) -> np.ndarray | None:
    """Mean over folds of the standard deviation (ddof = 1) over seeds of ``per_seed(fold)``
    (``(seeds, ...)``): how much retraining with another seed moves it. ``None`` for a
    trained method with one seed (not measured); zeros for a deterministic method."""
    folds = list(folds)
    values = [np.asarray(per_seed(f), np.float64) for f in folds]
    if not folds[0].seeded:
        return np.zeros(values[0].shape[1:])
    if folds[0].seeds < 2:
        return None
    return np.mean([v.std(axis=0, ddof=1) for v in values], axis=0)


def seed_sd(folds: Iterable[FoldEval], metric: str) -> float | None:
    """:func:`seed_spread` of the fold's ``metric``."""
    sd = seed_spread(folds, lambda f: [sm[metric] for sm in f.seed_metrics])
    return None if sd is None else float(sd)


def per_fold_frame(evals: Mapping[str, Mapping[str, Mapping[int, FoldEval]]]) -> pd.DataFrame:
    rows = [{"protocol": p, "method": m, "fold": k, "windows": ev.windows, **ev.metrics}
            for p in sorted(evals) for m in sorted(evals[p], key=method_rank)
            for k, ev in sorted(evals[p][m].items())]
    return pd.DataFrame(rows, columns=["protocol", "method", "fold", "windows", *METRIC_NAMES])


# --------------------------------------------------------------------------------------
# markdown
# --------------------------------------------------------------------------------------

DASH = "—"


def _header(metrics: Sequence[Metric], *extra: str) -> str:
    """A table's header row: Method, each metric with its unit, then ``extra`` columns."""
    return "| " + " | ".join(["Method", *(f"{m.name} [{m.unit}]" for m in metrics),
                              *extra]) + " |"


def _rule(columns: int) -> str:
    return "| " + " | ".join(["---"] * columns) + " |"


def _best(values: Mapping[str, float | None]) -> set[str]:
    """Rows holding the column minimum (ties all bold)."""
    have = {k: v for k, v in values.items() if v is not None and math.isfinite(v)}
    if not have:
        return set()
    low = min(have.values())
    return {k for k, v in have.items() if math.isclose(v, low, rel_tol=1e-12, abs_tol=0.0)}


def _bold(text: str, on: bool) -> str:
    return f"**{text}**" if on else text


def format_table(protocol_metrics: Mapping[str, Mapping[str, Any]],
                 methods: Sequence[str] | None = None) -> str:
    """Markdown table of ``mean ± std`` per method (rows) and metric; best mean in bold.

    ``protocol_metrics`` is one protocol of :func:`aggregate`; methods it lacks show "—".
    Methods not in ``methods`` (default :func:`method_order`) but present are appended. A
    method with fewer folds than the others is marked with † (its mean is over fewer
    folds).
    """
    methods = method_order() if methods is None else methods
    rows = [*methods, *sorted((m for m in protocol_metrics if m not in methods),
                              key=method_rank)]
    most = max((e["folds"] for e in protocol_metrics.values()), default=0)
    best = {m.name: _best({r: protocol_metrics[r][m.name]["mean"] if r in protocol_metrics
                           else None for r in rows}) for m in METRICS}
    v = VERDICT_METRIC
    lines = [_header(METRICS, "Folds (windows)", f"Seeds (seed SD of {v.name} [{v.unit}])"),
             _rule(len(METRICS) + 3)]
    for r in rows:
        e = protocol_metrics.get(r)
        if e is None:
            lines.append(f"| {label(r)} | " + " | ".join([DASH] * (len(METRICS) + 2)) + " |")
            continue
        cells = []
        for m in METRICS:
            mean, std = e[m.name]["mean"], e[m.name]["std"]
            cells.append(_bold(f"{mean:.{m.decimals}f} ± {std:.{m.decimals}f}",
                               r in best[m.name]))
        partial = " †" if e["folds"] < most else ""
        cells.append(f"{e['folds']}{partial} ({e['windows']})")
        sd = e[v.name].get("seed_sd")
        cells.append("deterministic" if sd == 0.0 else f"{e['seeds']} ({_sd(sd)})")
        lines.append(f"| {label(r)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_paper_table(protocol: str) -> str:
    paper = PAPER_TABLES[protocol]
    rows = [m for m in method_order() if m in paper]
    shown = [m for m in METRICS if m.in_paper]
    best = {m.name: _best({r: paper[r][m.name] for r in rows}) for m in shown}
    lines = [_header(shown), _rule(len(shown) + 1)]
    for r in rows:
        cells = [_bold(f"{paper[r][m.name]:.{m.decimals}f}", r in best[m.name])
                 for m in shown]
        lines.append(f"| {'Baseline' if r == BASELINE else label(r)} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def source_note(sources: set[str]) -> str:
    if sources == {"sim"}:
        return ("simulated sessions (the `simulate` stage's recorder, `src/hapticguide/sim/`), "
                "not the paper's recordings")
    if sources == {"real"}:
        return "real recordings (synced sessions with `source = real`)"
    if sources:
        return f"a mix of data sources ({', '.join(sorted(sources))})"
    return ("data whose source is not recorded (the default profile simulates its sessions, "
            "`src/hapticguide/sim/`)")


def table_markdown(protocol: str, metrics: Mapping[str, Any], root: Path | str,
                   sources: set[str]) -> str:
    _, name, what = TABLES[protocol]
    ours = metrics.get(protocol, {})
    parts = [
        f"# {name} analogue: prediction errors, {what} (`{protocol}`)",
        "",
        f"Ours: test windows of every fold, **mean ± std over folds** (std with ddof = 0, as "
        f"the MLflow parent runs), best per column in bold; {DASH}: not run (no prediction "
        f"files); †: fewer folds than the other methods. A GRU trained with several seeds "
        f"counts each fold once, with its seed mean; its seed SD is the mean over folds of "
        f"the standard deviation over seeds of the fold's MDE ({DASH}: one seed, not "
        f"measured). Computed from "
        f"`{Path(root) / protocol}/<method>/fold-<k>[-seed-<s>].parquet` only. Data: "
        f"{source_note(sources)}.",
        "",
        format_table(ours),
        "",
        "Baseline (delayed robot) is the paper's baseline (delay n fitted on each fold's "
        "training sessions); the ridge rows (ours) are closed-form linear maps of exactly "
        "the inputs of each GRU variant, fitted on the training sessions with the penalty "
        "chosen on the validation sessions; constant velocity and constant robot-relative "
        "pose are our extra baselines.",
        "",
        f"## The paper's {name} (for reference)",
        "",
        f"Moon & Seo's own numbers, **measured on the paper's private recordings** (6 "
        f"participants, about 150 sessions each, 55,599 windows); fold means as printed in "
        f"the paper, best in bold. Ours above are measured on {source_note(sources)}, so the "
        "two tables share the method and the metrics, not the data: compare the ordering "
        "and the gaps between methods, not the absolute values.",
        "",
        format_paper_table(protocol),
        "",
    ]
    return "\n".join(parts)


def _p(v: float | None) -> str:
    if v is None:
        return DASH
    if math.isclose(v, 1 / (1 + N_PERM)):  # no random sign pattern reached the observed mean
        return f"≤ {v:.1e}"
    if v < 1e-15:
        return "< 1e-15"
    return f"{v:.2g}" if v >= 1e-3 else f"{v:.1e}"


def _sd(v: float | None) -> str:
    return DASH if v is None else f"{v:.4f}"


def ablation_markdown(abl: Mapping[str, Mapping[str, Any]]) -> str:
    parts = [
        "# Does a modality help? Paired comparisons",
        "",
        "Each row compares method B with method A on the same test windows (matched by "
        "participant, session and start time within each fold); differences are **B - A**, "
        "so negative means B predicts better. Per-fold columns: mean ± std over folds of the "
        "fold's MDE/FDE difference. Per-window column: mean over all matched windows of the "
        "per-window mean displacement error difference, with a 95 % bootstrap CI that "
        "resamples whole sessions. p (sign-flip): paired sign-flip permutation test of that "
        "mean, flipping whole sessions (exact when a protocol has at most 16 sessions, else "
        f"{N_PERM} seeded draws). Windows overlap (stride 1), so windows of one session are "
        "not independent: the session-level test and CI carry the verdict; the window-level "
        "Wilcoxon signed-rank p is shown for reference and is optimistic. A method trained "
        "with several seeds enters with its seed mean per window; seed SD: the standard "
        "deviation over seeds of the per-window ΔMDE (seed s of B against seed s of A), how "
        "far the difference moves when the models are retrained (0: both deterministic; "
        f"{DASH}: one seed, not measured). Verdict: better/worse when p (sign-flip) < "
        f"{ALPHA}, the CI excludes 0 and |ΔMDE| exceeds twice the seed SD; undecided (1 "
        "seed) when the test would decide but the seed SD is not measured (train more "
        "seeds: `dvc exp run -S train.seeds=3`).",
        "",
    ]
    for protocol, rows in abl.items():
        parts += [f"## {protocol}", ""]
        if not rows:
            parts += [f"No pair of methods to compare ({label(R)} or the variants were not "
                      "run).", ""]
            continue
        parts += ["| B vs A | Folds | Windows (sessions) | ΔMDE [m] per fold | "
                  "ΔFDE [m] per fold | ΔMDE [m] per window (95 % CI) | p (sign-flip, "
                  "sessions) | p (Wilcoxon, windows) | Seeds (seed SD of ΔMDE [m]) | Verdict |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for key, r in rows.items():
            b, a = key.split("_vs_")
            parts.append(
                f"| {label(b)} vs {label(a)} | {r['folds']} | {r['windows']} "
                f"({r['sessions']}) | {r['dMDE']['mean']:+.4f} ± {r['dMDE']['std']:.4f} | "
                f"{r['dFDE']['mean']:+.4f} ± {r['dFDE']['std']:.4f} | "
                f"{r['window_dMDE_m']:+.4f} [{r['ci95_low']:+.4f}, {r['ci95_high']:+.4f}] | "
                f"{_p(r['p_sign_flip'])} | {_p(r['p_wilcoxon'])} | "
                f"{r['seeds']} ({_sd(r['seed_sd_dMDE_m'])}) | {r['verdict']} |")
            if r["unmatched"]:
                parts.append(f"|  | ({r['unmatched']} windows evaluated by only one of the "
                             "two were left out) | | | | | | | | |")
        parts.append("")
        parts += informed_modalities_markdown(rows)
    return "\n".join(parts)


def probed() -> tuple[tuple[str, str, str], ...]:
    """(modality, GRU with, GRU without): the additions a linear probe can vouch for, each
    declared modality on top of R, then depth given haptics (R+H+D against R+H)."""
    return (*((m.letter, registry.Variant((m,)).name, R) for m in registry.modalities()),
            (f"{registry.DEPTH.letter} given {registry.HAPTIC.letter}", RHD, RH))


def informed_modalities_markdown(rows: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Where the linear probe finds that a modality carries information (its ridge with
    the modality beats the ridge without), whether the GRU with it is at most twice the
    seed SD worse than the GRU without: a model that cannot use an informative input
    should at least not be hurt by it."""
    out = []
    for name, with_, without in probed():
        gru, probe = (rows.get(f"{b}_vs_{a}") for b, a in (
            (with_, without), (ridge_method(with_), ridge_method(without))))
        if gru is None or probe is None or probe["verdict"] != "better":
            continue
        sd = gru["seed_sd_dMDE_m"]
        holds = ("not measured (1 seed)" if sd is None else
                 "yes" if gru["window_dMDE_m"] <= 2 * sd else "**no**")
        out.append(f"| {name} | {probe['window_dMDE_m'] * 1000:+.1f} | "
                   f"{gru['window_dMDE_m'] * 1000:+.1f} ({gru['verdict']}) | "
                   f"{DASH if sd is None else f'{2 * sd * 1000:.1f}'} | {holds} |")
    if not out:
        return []
    return ["Modalities the linear probe finds informative (ridge with - ridge without is "
            "better): is the GRU with the modality at most twice the seed SD worse than "
            "the GRU without? ΔMDE per window in mm. Where it is not, the GRU fails to use "
            "an input that carries information: see the training curves "
            "(`reports/training/<protocol>-<variant>.png`) and the per-participant errors "
            "(`unseen_participants.md`).", "",
            "| modality | probe: ridge with - without | GRU with - without (verdict) | "
            "2 x seed SD | not worse by more |", "| --- | --- | --- | --- | --- |",
            *out, ""]
