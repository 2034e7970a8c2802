"""Per-fold min/max normalizers of the window features (paper §III-B).

The paper normalizes every input to [-1, 1]. The statistics must come from the fold's
*training* sessions only (not val, not test), otherwise test ranges leak into the model;
that is why windows are stored in physical units and every fold gets its own normalizer,
``<folds.norm_dir>/<protocol>-<fold>.json``, saved beside each model so a checkpoint is
usable on new data alone.

Feature groups: ``R`` (v_l, v_r, dx_R, dy_R, dth_R), ``P`` (x_HR, y_HR, th_HR), ``H``
(r_x, r_y). Each group is fitted on the rows that have it: ``H`` only from windows with
haptic (NaN rows are skipped), so sessions without a haptic device do not drag the range
to 0. The depth latent ``D`` gets its own normalizer in the training stage, fitted on the
fold's training-session latents (its VAE is per fold, so it cannot exist here): build it
with ``MinMaxNormalizer({"D": ("z0", ..., "z4")}).fit({"D": latents})``.

Mapping: ``y = 2 (x - min) / (max - min) - 1``; a constant feature (``max == min``) maps
to 0 and inverts to ``min``, without a division by zero. Values outside the training range
map outside [-1, 1] on purpose: clipping would break the inverse and hide a domain shift.

File format (JSON)::

    {"format_version": 1, "kind": "minmax", "range": [-1, 1],
     "groups": {"R": {"features": ["v_l", ...], "min": [...], "max": [...],
                      "windows": 812, "values": 16240}, ...},
     "fitted_on": {"protocol": "seen", "fold": 0, "sessions": ["p01/s001", ...],
                   "windows": 812}}

A group with no fitted data (e.g. ``H`` when no training session has haptic) has ``min`` and
``max`` null; transforming it raises.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hapticguide.data.features import feature_groups
from hapticguide.io import atomic_write_json

FORMAT_VERSION = 1


class MinMaxNormalizer:
    """Per-feature min/max scaling to [-1, 1], grouped by modality."""

    def __init__(self, groups: Mapping[str, Sequence[str]] | None = None) -> None:
        self.features: dict[str, tuple[str, ...]] = {
            g: tuple(names) for g, names in (groups or feature_groups()).items()}
        self.min: dict[str, np.ndarray | None] = dict.fromkeys(self.features)
        self.max: dict[str, np.ndarray | None] = dict.fromkeys(self.features)
        self.counts: dict[str, dict[str, int]] = {
            g: {"windows": 0, "values": 0} for g in self.features}
        self.fitted_on: dict[str, Any] = {}

    # -- fitting -------------------------------------------------------------------------

    def fit(self, arrays: Mapping[str, np.ndarray], *, sessions: Sequence[str] | None = None,
            **provenance: Any) -> MinMaxNormalizer:
        """Fit each group on ``arrays[group]`` shaped ``(..., k)``; returns ``self``.

        A leading-axis row (a window) with any NaN is skipped for that group, which is how
        windows without haptic are left out of ``H``. ``sessions`` and ``provenance`` are
        stored in ``fitted_on`` so the file says what it was fitted on.
        """
        n_windows = 0
        for g, names in self.features.items():
            if g not in arrays:
                raise KeyError(f"no array for feature group {g!r}")
            x = np.asarray(arrays[g], dtype=np.float64)
            if x.shape[-1] != len(names):
                raise ValueError(f"group {g}: last axis has {x.shape[-1]} features, "
                                 f"expected {len(names)} {names}")
            if x.ndim == 1:
                x = x[None]
            rows = x.reshape(x.shape[0], int(np.prod(x.shape[1:-1])), len(names))
            n_windows = max(n_windows, rows.shape[0])
            ok = np.isfinite(rows).all(axis=(1, 2))
            vals = rows[ok].reshape(-1, len(names))
            self.counts[g] = {"windows": int(ok.sum()), "values": int(vals.shape[0])}
            if vals.shape[0] == 0:
                self.min[g] = self.max[g] = None
            else:
                self.min[g], self.max[g] = vals.min(axis=0), vals.max(axis=0)
        self.fitted_on = {**provenance, "windows": n_windows}
        if sessions is not None:
            self.fitted_on["sessions"] = sorted(sessions)
        return self

    def is_fitted(self, group: str) -> bool:
        """Whether ``group`` had data to fit on."""
        return self.min.get(group) is not None

    def _stats(self, group: str) -> tuple[np.ndarray, np.ndarray]:
        if group not in self.features:
            raise KeyError(f"unknown feature group {group!r}; have {list(self.features)}")
        lo, hi = self.min[group], self.max[group]
        if lo is None or hi is None:
            raise ValueError(f"feature group {group} was not fitted: no training window had "
                             "it (e.g. no haptic in the fold's training sessions)")
        return lo, hi

    # -- mapping -------------------------------------------------------------------------

    def transform(self, x: np.ndarray, group: str) -> np.ndarray:
        """Physical ``(..., k)`` -> [-1, 1] (outside for values beyond the fitted range)."""
        lo, hi = self._stats(group)
        span = hi - lo
        const = span == 0
        scale = np.where(const, 0.0, 2.0 / np.where(const, 1.0, span))
        return (np.asarray(x, dtype=np.float64) - lo) * scale - np.where(const, 0.0, 1.0)

    def inverse_transform(self, y: np.ndarray, group: str) -> np.ndarray:
        """[-1, 1] ``(..., k)`` -> physical units; a constant feature returns its value."""
        lo, hi = self._stats(group)
        return (np.asarray(y, dtype=np.float64) + 1.0) * ((hi - lo) / 2.0) + lo

    def scale(self, group: str) -> np.ndarray:
        """``(k,)`` physical units per normalized unit: how a spread maps back."""
        lo, hi = self._stats(group)
        return (hi - lo) / 2.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description: feature names, min, max, and what it was fitted on."""
        groups = {}
        for g, names in self.features.items():
            lo, hi = self.min[g], self.max[g]
            groups[g] = {"features": list(names),
                         "min": None if lo is None else [float(v) for v in lo],
                         "max": None if hi is None else [float(v) for v in hi],
                         **self.counts[g]}
        return {"format_version": FORMAT_VERSION, "kind": "minmax", "range": [-1, 1],
                "groups": groups, "fitted_on": self.fitted_on}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MinMaxNormalizer:
        """Inverse of :meth:`to_dict` (float64 values round-trip exactly through JSON)."""
        if d.get("kind") != "minmax":
            raise ValueError(f"not a min/max normalizer: kind={d.get('kind')!r}")
        norm = cls({g: v["features"] for g, v in d["groups"].items()})
        for g, v in d["groups"].items():
            for key, target in (("min", norm.min), ("max", norm.max)):
                target[g] = None if v[key] is None else np.asarray(v[key], dtype=np.float64)
                if target[g] is not None and target[g].shape != (len(v["features"]),):
                    raise ValueError(f"group {g}: {key} has {target[g].size} values for "
                                     f"{len(v['features'])} features")
            norm.counts[g] = {"windows": int(v.get("windows", 0)),
                              "values": int(v.get("values", 0))}
        norm.fitted_on = dict(d.get("fitted_on", {}))
        return norm

    def save(self, path: Path | str) -> Path:
        """Write :meth:`to_dict` atomically as JSON."""
        path = Path(path)
        atomic_write_json(self.to_dict(), path)
        return path

    @classmethod
    def load(cls, path: Path | str) -> MinMaxNormalizer:
        """Read a file written by :meth:`save`."""
        return cls.from_dict(json.loads(Path(path).read_text()))

    def __repr__(self) -> str:
        return f"MinMaxNormalizer(groups={list(self.features)}, fitted_on={self.fitted_on})"


def norm_path(norm_dir: Path | str, protocol: str, fold: int) -> Path:
    """``<norm_dir>/<protocol>-<fold>.json``."""
    return Path(norm_dir) / f"{protocol}-{fold}.json"
