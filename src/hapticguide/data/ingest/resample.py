"""Resampling rules from native sensor rates onto the tick grid (all vectorised).

* **Poses** are interpolated between the two samples around a tick: position linearly,
  yaw along the shortest arc. A tick whose neighbours are more than ``max_gap`` apart (or
  that lies outside the stream) is invalid: there is no interpolation across a gap.
* **Commands** are held: the last command at or before the tick, if it is at most
  ``max_gap`` old (a controller that stopped publishing is not still commanding).
* **Haptic** positions are interpolated like poses (no angle).
* **Depth** is the newest frame stamped at or before the tick, if at most ``tolerance``
  old, else none: an observation never uses a frame taken after its tick (causality), so a
  frame stamped 1 ms after the tick belongs to the next one.

Every function returns the values and a validity mask; the caller decides what an invalid
tick means (a segment split for required streams, null for optional modalities).
"""

from __future__ import annotations

import numpy as np

from hapticguide.geometry import wrap_angle


def tick_grid(start_ns: int, end_ns: int, tick_ns: int) -> np.ndarray:
    """Ticks at absolute multiples of the tick period inside [start, end]."""
    first = -(-start_ns // tick_ns) * tick_ns
    if first > end_ns:
        return np.zeros(0, np.int64)
    return np.arange(first, end_ns + 1, tick_ns, dtype=np.int64)


def _bracket(t: np.ndarray, ticks: np.ndarray, max_gap_ns: int):
    j = np.searchsorted(t, ticks, side="right") - 1
    inside = (j >= 0) & (j < t.size)
    jl = np.clip(j, 0, max(t.size - 1, 0))
    jr = np.clip(j + 1, 0, max(t.size - 1, 0))
    exact = inside & (t[jl] == ticks) if t.size else np.zeros(ticks.size, bool)
    span = t[jr] - t[jl] if t.size else np.zeros(ticks.size, np.int64)
    valid = exact | (inside & (j + 1 < t.size) & (span <= max_gap_ns) & (span > 0))
    w = np.where(span > 0, (ticks - t[jl]) / np.maximum(span, 1), 0.0) if t.size else \
        np.zeros(ticks.size)
    return jl, jr, np.where(exact, 0.0, w), valid


def interp_linear(t: np.ndarray, values: np.ndarray, ticks: np.ndarray,
                  max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of ``values`` (n, k) at ``ticks``; (ticks, k) and validity."""
    jl, jr, w, valid = _bracket(t, ticks, max_gap_ns)
    if t.size == 0:
        return np.full((ticks.size, values.shape[1]), np.nan), valid
    out = values[jl] + w[:, None] * (values[jr] - values[jl])
    return out, valid


def interp_pose(t: np.ndarray, pose: np.ndarray, ticks: np.ndarray,
                max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """(x, y, yaw) at ``ticks``: position linear, yaw on the shortest arc."""
    jl, jr, w, valid = _bracket(t, ticks, max_gap_ns)
    if t.size == 0:
        return np.full((ticks.size, 3), np.nan), valid
    xy = pose[jl, :2] + w[:, None] * (pose[jr, :2] - pose[jl, :2])
    yaw = wrap_angle(pose[jl, 2] + w * wrap_angle(pose[jr, 2] - pose[jl, 2]))
    return np.column_stack([xy, yaw]), valid


def hold(t: np.ndarray, values: np.ndarray, ticks: np.ndarray,
         max_age_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Last sample at or before each tick, if at most ``max_age`` old."""
    j = np.searchsorted(t, ticks, side="right") - 1
    valid = j >= 0
    jc = np.clip(j, 0, max(t.size - 1, 0))
    if t.size == 0:
        return np.full((ticks.size, values.shape[1]), np.nan), valid
    valid &= (ticks - t[jc]) <= max_age_ns
    return values[jc], valid


def latest(t: np.ndarray, ticks: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Index of the newest sample stamped at or before each tick, valid if at most
    ``tolerance`` old (``t`` sorted)."""
    j = np.searchsorted(t, ticks, side="right") - 1
    valid = j >= 0
    j = np.clip(j, 0, max(t.size - 1, 0))
    if t.size:
        valid &= (ticks - t[j]) <= tolerance_ns
    return j, valid


def segments(valid: np.ndarray) -> np.ndarray:
    """Segment id per tick (runs of consecutive valid ticks), -1 for invalid ticks."""
    starts = valid & ~np.r_[False, valid[:-1]]
    ids = np.cumsum(starts) - 1
    return np.where(valid, ids, -1)
