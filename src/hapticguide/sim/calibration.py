"""Does the simulator look like the paper's data? Figures on 4 Hz samples of the truth.

Per participant: mean walking speed, lateral sway peak-to-peak, torso yaw oscillation, and
the paper's delayed-robot baseline (``n`` fitted on that participant's sessions, evaluated on
20-tick windows: 8 observed, 12 predicted). The targets come from the paper's Table I and
the gait literature quoted in design §4.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hapticguide.baselines import delayed_robot_predict, fit_delay
from hapticguide.geometry import relative_pose, wrap_angle
from hapticguide.metrics import summarize

PAPER_BASELINE = {"MDE": 0.0813, "FDE": 0.0963, "MAE": 7.543, "FAE": 8.978}
TOLERANCE = 0.35
TARGETS = {"best_n": (6, 10), "sway_pp_m": (0.04, 0.08), "speed_m_s": (0.3, 0.6)}


@dataclass
class TickSamples:
    """One session's truth sampled on the tick grid (the same instants ``sync`` uses)."""

    robot: np.ndarray  # (T, 3)
    torso: np.ndarray  # (T, 3) torso marker pose
    walk: np.ndarray  # (T, 3) walking path without gait (to isolate sway and yaw wobble)


def _windows(a: np.ndarray, length: int) -> np.ndarray:
    return np.lib.stride_tricks.sliding_window_view(a, length, axis=0).transpose(0, 2, 1)


def baseline_windows(
    samples: list[TickSamples], n: int, obs: int, pred: int
) -> tuple[np.ndarray, np.ndarray]:
    """Delayed-robot predictions and truths for all stride-1 windows with robot history n."""
    preds, trues = [], []
    for s in samples:
        start = max(0, n - (obs - 1))  # first window whose robot(t0 - n) exists
        if len(s.robot) - start < obs + pred:
            continue
        h = _windows(s.torso[start:], obs + pred)
        r = _windows(s.robot[start - n + obs - 1 : len(s.robot) - n], pred + 1)
        k = min(len(h), len(r))
        preds.append(delayed_robot_predict(r[:k], h[:k, obs - 1], n))
        trues.append(h[:k, obs:])
    if not preds:
        return np.zeros((0, pred, 3)), np.zeros((0, pred, 3))
    return np.concatenate(preds), np.concatenate(trues)


def gait_figures(samples: list[TickSamples], tick_hz: float) -> dict[str, float]:
    """Mean walking speed, lateral sway peak-to-peak and torso yaw oscillation amplitude."""
    speeds, sway, yaw = [], [], []
    for s in samples:
        step = np.hypot(*np.diff(s.walk[:, :2], axis=0).T) * tick_hz
        moving = step > 0.15
        speeds.append(step[moving])
        lateral = relative_pose(s.walk, s.torso)[:, 1]
        dyaw = np.degrees(wrap_angle(s.torso[:, 2] - s.walk[:, 2]))
        # peak-to-peak over ~one stride (2 s) windows while walking, then the median
        w = round(2 * tick_hz)
        for i in range(0, len(lateral) - w, w):
            if moving[i : i + w].all():
                sway.append(np.ptp(lateral[i : i + w]))
                yaw.append(np.ptp(dyaw[i : i + w]) / 2)
    return {
        "speed_m_s": float(np.concatenate(speeds).mean()),
        "sway_pp_m": float(np.median(sway)) if sway else float("nan"),
        "yaw_osc_deg": float(np.median(yaw)) if yaw else float("nan"),
    }


def calibrate(
    samples: list[TickSamples], tick_hz: float, obs: int, pred: int, max_delay: int
) -> dict[str, object]:
    """All calibration figures for one group of sessions (one participant or everyone)."""
    n, curve = fit_delay([s.robot for s in samples], [s.torso for s in samples], max_delay)
    p, t = baseline_windows(samples, n, obs, pred)
    return {
        "sessions": len(samples),
        "windows": len(p),
        "best_n": n,
        "delay_distance_m": {str(k): round(v, 4) for k, v in curve.items()},
        "baseline": summarize(p, t) if len(p) else None,
        **gait_figures(samples, tick_hz),
    }


def check_targets(fig: dict[str, object]) -> dict[str, bool]:
    """Which calibration targets one group of sessions meets."""
    ok = {
        "best_n": TARGETS["best_n"][0] <= fig["best_n"] <= TARGETS["best_n"][1],
        "sway_pp_m": TARGETS["sway_pp_m"][0] <= fig["sway_pp_m"] <= TARGETS["sway_pp_m"][1],
        "speed_m_s": TARGETS["speed_m_s"][0] <= fig["speed_m_s"] <= TARGETS["speed_m_s"][1],
    }
    base = fig["baseline"] or {}
    for k, paper in PAPER_BASELINE.items():
        ok[k] = k in base and abs(base[k] - paper) <= TOLERANCE * paper
    return ok
