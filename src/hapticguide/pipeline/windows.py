"""The ``windows`` stage: window shards, then the folds and every fold's normalizer.

The three outputs are one stage because the folds are drawn from the sessions that have
windows and each normalizer is fitted on its fold's training windows
(:mod:`hapticguide.data.windows`, :mod:`hapticguide.data.folds`,
:mod:`hapticguide.data.normalize`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from hapticguide.config import FoldParams, Params
from hapticguide.data.folds import iter_folds, make_folds, write_folds
from hapticguide.data.normalize import MinMaxNormalizer, norm_path
from hapticguide.data.windows import (
    build_windows,
    load_windows,
    sessions_with_windows,
    window_arrays,
)
from hapticguide.io import remove_stale


def run_windows_stage(params: Params) -> dict[str, Any]:
    """The whole ``windows`` DVC stage: shards, ``folds.json`` and every fold's normalizer.

    Returns ``{"windows": summary, "folds": folds, "normalizers": {name: path}}``.
    """
    summary = build_windows(params)
    counts = {sid: s["windows"] for sid, s in summary["sessions"].items()}
    folds = make_folds(sessions_with_windows(summary), params.folds,
                       excluded=summary["no_windows"], windows=counts)
    write_folds(folds, params.folds.out)
    table = load_windows(params.windows.out_dir)
    norms = write_normalizers(params, folds, table)
    return {"windows": summary, "folds": folds, "normalizers": {k: str(v)
                                                                for k, v in norms.items()}}


def write_normalizers(params: Params | FoldParams, folds: Mapping[str, Any],
                      table: pa.Table) -> dict[str, Path]:
    """Fit and save one normalizer per fold of both protocols on its ``train`` sessions.

    ``table`` holds the windows (:func:`hapticguide.data.windows.load_windows`); it is turned into
    arrays once and masked per fold. Normalizer files of folds that no longer exist are
    removed. Returns ``{"<protocol>-<fold>": path}``.
    """
    fp = params.folds if isinstance(params, Params) else params
    arrays = window_arrays(table)
    ids = arrays.session_id
    out_dir = Path(fp.norm_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    every = [f for protocol in folds["protocols"] for f in iter_folds(folds, protocol)]
    for f in every:
        train = sorted(f.train)
        mask = np.isin(ids, np.asarray(train, dtype=str))
        missing = sorted(set(train) - set(ids[mask]))
        if missing:
            raise ValueError(f"{f.name}: training sessions without windows in the table: "
                             f"{missing[:5]} (folds and windows disagree)")
        sub = arrays.select(mask)
        norm = MinMaxNormalizer().fit(sub.features(), sessions=train, protocol=f.protocol,
                                      fold=f.fold)
        written[f.name] = norm.save(norm_path(out_dir, f.protocol, f.fold))
    remove_stale(out_dir, ["*.json"], written.values())
    return written
