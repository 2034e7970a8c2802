"""Trajectory error metrics of the paper (§IV-B), vectorised over windows.

All functions take predicted and true future poses shaped ``(windows, steps, 3)`` with
``(x, y, yaw)`` in metres/radians and return errors per window and step, so the report can
aggregate per horizon, per fold or per window (for paired tests) from the same numbers.
"""

from __future__ import annotations

import numpy as np

from hapticguide.geometry import wrap_angle


def displacement_errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Euclidean position error per window and step, metres."""
    return np.hypot(pred[..., 0] - true[..., 0], pred[..., 1] - true[..., 1])


def angle_errors_deg(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Absolute heading error per window and step, degrees, wrapped to [0, 180]."""
    return np.degrees(np.abs(wrap_angle(pred[..., 2] - true[..., 2])))


def summarize(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """MDE/FDE [m] and MAE/FAE [deg]: mean over all steps, and the final step only."""
    de = displacement_errors(pred, true)
    ae = angle_errors_deg(pred, true)
    return {
        "MDE": float(de.mean()),
        "FDE": float(de[:, -1].mean()),
        "MAE": float(ae.mean()),
        "FAE": float(ae[:, -1].mean()),
    }
