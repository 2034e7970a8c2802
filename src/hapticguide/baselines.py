"""Non-learned predictors of the person's future pose.

The paper's baseline (§IV-B): the person keeps the pose relative to where the robot was
``n`` ticks earlier; ``n`` minimises the mean distance between the person and the robot
``n`` ticks before, on training data only.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hapticguide.geometry import compose, relative_pose


def delay_distance(robot: Sequence[np.ndarray], human: Sequence[np.ndarray], n: int) -> float:
    """Mean distance between the person at t and the robot at t - n over sessions."""
    total, count = 0.0, 0
    for r, h in zip(robot, human, strict=True):
        if len(r) <= n:
            continue
        d = np.hypot(*(h[n:, :2] - r[: len(r) - n, :2]).T)
        total += float(d.sum())
        count += d.size
    if count == 0:
        raise ValueError(f"no session is longer than the delay n={n}")
    return total / count


def fit_delay(
    robot: Sequence[np.ndarray], human: Sequence[np.ndarray], max_delay: int
) -> tuple[int, dict[int, float]]:
    """The paper's ``n``: the delay (ticks) with the smallest person-to-delayed-robot distance."""
    curve = {n: delay_distance(robot, human, n) for n in range(0, max_delay + 1)}
    return min(curve, key=curve.get), curve


def delayed_robot_predict(robot: np.ndarray, human_last: np.ndarray, n: int) -> np.ndarray:
    """Predict future human poses from robot poses ``n`` ticks earlier.

    ``robot`` is ``(windows, pred + 1, 3)``: the robot pose ``n`` ticks before the last
    observed tick up to ``n`` ticks before the last predicted tick. ``human_last`` is the
    last observed human pose ``(windows, 3)``. Returns ``(windows, pred, 3)``.
    """
    offset = relative_pose(robot[:, 0], human_last)  # person relative to robot(t0 - n)
    return compose(robot[:, 1:], offset[:, None, :])
