"""Write and read prediction files (schema: :func:`hapticguide.data.schema.predictions_schema`).

Every method writes ``data/predictions/<protocol>/<method>/fold-<k>.parquet``, a method
trained with several seeds (the GRU) one file per seed, ``fold-<k>-seed-<s>.parquet``
(:func:`prediction_path`); metrics are
always computed from these files (the training runs log the same numbers, computed by the
same :func:`hapticguide.evaluation.metrics.summarize` on the same arrays).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from hapticguide.data.schema import predictions_schema
from hapticguide.io import atomic_path, fixed_list, list_column, remove_stale

if TYPE_CHECKING:
    from hapticguide.data.windows import WindowArrays


@dataclass(frozen=True)
class Spread:
    """Where a probabilistic prediction says the person may be: per window and predicted
    tick a Gaussian over the world position and a normal over the heading.

    ``conformal`` is the split-conformal factor of each tick's covariance, fitted on the
    fold's validation windows (:func:`hapticguide.evaluation.uncertainty.conformal_scale`):
    ``cov * conformal[:, None, None]`` is the recalibrated prediction. ``source`` says
    where the Gaussian comes from: ``head`` (a model's Gaussian head) or ``residuals``
    (a point predictor's validation residuals, per tick in the robot's frame)."""

    cov: np.ndarray  # (n, pred, 2, 2) world position covariance, m²
    yaw_sd: np.ndarray  # (n, pred) heading standard deviation, rad
    conformal: np.ndarray  # (pred,) factor on cov
    source: str
    conformal_windows: int  # validation windows the factor was fitted on

    SOURCES = ("head", "residuals")

    def __post_init__(self) -> None:
        if self.source not in self.SOURCES:
            raise ValueError(f"spread source {self.source!r} is not one of {self.SOURCES}")

    def calibrated(self) -> np.ndarray:
        """The recalibrated covariances ``(n, pred, 2, 2)``."""
        return self.cov * self.conformal[None, :, None, None]


@dataclass
class Predictions:
    """Test-window predictions of one method on one fold."""

    protocol: str
    fold: int
    method: str
    participant: np.ndarray  # (n,) str
    session: np.ndarray  # (n,) str
    start_t_ns: np.ndarray  # (n,) int64
    t_ns: np.ndarray  # (n, pred) int64
    pred: np.ndarray  # (n, pred, 3) world x, y, yaw
    true: np.ndarray  # (n, pred, 3)
    seed: int | None = None  # training seed; None for a deterministic method
    spread: Spread | None = None  # the predicted Gaussians (probabilistic methods)


RIDGE_PREFIX = "ridge_"  #: the method id of the ridge of a variant's inputs: ``ridge_<variant>``


def ridge_method(variant: str) -> str:
    """The method id (prediction folder, table key) of the ridge on ``variant``'s inputs."""
    return f"{RIDGE_PREFIX}{variant}"


GAUSSIAN_PREFIX = "gauss_"  #: a variant's GRU with the Gaussian head: ``gauss_<variant>``


def gaussian_method(variant: str) -> str:
    """The method id of ``variant``'s GRU trained with the Gaussian head (NLL)."""
    return f"{GAUSSIAN_PREFIX}{variant}"


def prediction_path(root: Path | str, protocol: str, method: str, fold: int,
                    seed: int | None = None) -> Path:
    name = f"fold-{fold}.parquet" if seed is None else f"fold-{fold}-seed-{seed}.parquet"
    return Path(root) / protocol / method / name


def predictions_of(wa: WindowArrays, pred: np.ndarray, protocol: str, fold: int,
                   method: str, seed: int | None = None,
                   spread: Spread | None = None) -> Predictions:
    """The :class:`Predictions` record of ``pred`` ``(n, pred, 3)`` on the windows ``wa``:
    the one constructor every predicting stage uses."""
    obs = wa.obs_steps
    return Predictions(protocol=protocol, fold=fold, method=method,
                       participant=wa.participant, session=wa.session,
                       start_t_ns=wa.start_t_ns, t_ns=wa.t_ns[:, obs:],
                       pred=pred, true=wa.human_world[:, obs:], seed=seed, spread=spread)


def remove_stale_folds(root: Path | str, protocol: str, methods: Sequence[str],
                 folds: Sequence[int]) -> list[Path]:
    """Delete ``fold-<k>.parquet`` (and leftover ``.tmp``) of folds not in ``folds``."""
    keep = {prediction_path(root, protocol, m, k) for m in methods for k in folds}
    return [f for m in methods
            for f in remove_stale(Path(root) / protocol / m, ["fold-*.parquet", "fold-*.tmp"],
                                  keep)]


def prediction_files(root: Path | str) -> list[Path]:
    """Every ``<protocol>/<method>/fold-<k>[-seed-<s>].parquet`` under ``root`` (temp files
    excluded)."""
    return sorted(Path(root).glob("*/*/fold-*.parquet"))


def write_predictions(p: Predictions, root: Path | str) -> Path:
    """Write atomically (temp file, then rename)."""
    steps = p.t_ns.shape[1]
    meta = {"protocol": p.protocol, "fold": p.fold, "method": p.method, "pred_steps": steps}
    if p.seed is not None:
        meta["seed"] = p.seed
    columns = [
        pa.array(p.participant.astype(str)), pa.array(p.session.astype(str)),
        pa.array(p.start_t_ns.astype(np.int64)),
        fixed_list(p.t_ns.astype(np.int64), pa.int64()),
        fixed_list(p.pred.astype(np.float64), pa.float64()),
        fixed_list(p.true.astype(np.float64), pa.float64()),
    ]
    if p.spread is not None:
        meta["spread_source"] = p.spread.source
        meta["conformal_scale"] = json.dumps([float(v) for v in p.spread.conformal])
        meta["conformal_windows"] = p.spread.conformal_windows
        columns += [fixed_list(p.spread.cov.astype(np.float64), pa.float64()),
                    fixed_list(p.spread.yaw_sd.astype(np.float64), pa.float64())]
    table = pa.Table.from_arrays(columns, schema=predictions_schema(steps, meta,
                                                                    p.spread is not None))
    path = prediction_path(root, p.protocol, p.method, p.fold, p.seed)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path


def read_predictions(path: Path | str) -> Predictions:
    table = pq.read_table(path)
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    steps = int(meta["pred_steps"])

    def arr(name: str, shape: tuple[int, ...]) -> np.ndarray:
        return list_column(table, name, shape)[0]

    spread = None
    if "spread_source" in meta:
        spread = Spread(cov=arr("cov", (steps, 2, 2)), yaw_sd=arr("yaw_sd", (steps,)),
                        conformal=np.asarray(json.loads(meta["conformal_scale"]), float),
                        source=meta["spread_source"],
                        conformal_windows=int(meta["conformal_windows"]))
    return Predictions(
        protocol=meta["protocol"], fold=int(meta["fold"]), method=meta["method"],
        participant=np.asarray(table.column("participant").to_pylist()),
        session=np.asarray(table.column("session").to_pylist()),
        start_t_ns=table.column("start_t_ns").to_numpy(),
        t_ns=arr("t_ns", (steps,)), pred=arr("pred", (steps, 3)), true=arr("true", (steps, 3)),
        seed=int(meta["seed"]) if "seed" in meta else None, spread=spread,
    )
