"""Non-learned predictors of the person's future pose.

Every predictor maps windows (:class:`hapticguide.data.windows.WindowArrays`) to the person's
world poses ``(windows, pred_steps, 3)`` (x, y, yaw) over the predicted ticks, with no
per-window Python loop:

- ``delayed_robot`` (the paper's baseline, §IV-B): the person keeps the pose relative to
  where the robot was ``n`` ticks earlier; ``n`` minimises the mean distance between the
  person at ``t`` and the robot at ``t - n`` on *training* data only
  (:func:`fit_delay_windows`; :func:`fit_delay` is the same fit on whole sessions, used by
  the simulator calibration).
- ``const_velocity``: the last observed world velocity (position step and yaw step between
  the last two observed ticks) is extrapolated over the predicted ticks.
- ``const_relative``: the person keeps the pose relative to the robot it had at the last
  observed tick (``P`` at ``t0``), composed with the known future robot poses. It is the
  delayed-robot baseline with ``n = 0``.

Only ``delayed_robot`` is fitted. Every method is scored on the same windows of a fold:
:func:`hapticguide.data.windows.evaluation_windows`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from hapticguide.geometry import compose, relative_pose, wrap_angle

if TYPE_CHECKING:
    from hapticguide.data.windows import WindowArrays

METHODS = ("delayed_robot", "const_velocity", "const_relative")


# --------------------------------------------------------------------------------------
# the paper's delayed-robot baseline
# --------------------------------------------------------------------------------------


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


def max_window_delay(wa: WindowArrays) -> int:
    """The largest delay every window supports: ``obs_steps - 1 + history``."""
    return wa.obs_steps - 1 + wa.history


def check_max_delay(max_delay: int, wa: WindowArrays) -> None:
    """``ValueError`` when ``baselines.max_delay_steps`` exceeds what the windows hold."""
    hi = max_window_delay(wa)
    if not 0 <= max_delay <= hi:
        raise ValueError(
            f"baselines.max_delay_steps = {max_delay} is outside 0..{hi}: windows keep the "
            f"robot pose only up to obs_steps - 1 + robot_history_steps = "
            f"{wa.obs_steps} - 1 + {wa.history} = {hi} ticks before the last observed tick. "
            "Lower baselines.max_delay_steps or raise windows.robot_history_steps.")


def delay_distance_windows(robot_world: np.ndarray, human_world: np.ndarray, history: int,
                           n: int) -> tuple[float, int]:
    """Mean distance between the person at tick t and the robot at t - n, over windows.

    ``robot_world`` is ``(windows, history + steps, 3)`` (the window's ticks preceded by
    ``history`` robot ticks), ``human_world`` ``(windows, steps, 3)``. Each window gives the
    pairs ``(human[t], robot[t - n])`` for every window tick t whose ``t - n`` lies inside
    ``robot_world``. Returns ``(mean distance [m], number of pairs)``. Windows overlap
    (stride 1), so a tick in the middle of a segment counts once per window holding it, as
    in the windows every method is trained and scored on.
    """
    steps = human_world.shape[1]
    if robot_world.shape[1] != history + steps:
        raise ValueError(f"robot_world has {robot_world.shape[1]} ticks, expected history "
                         f"{history} + steps {steps}")
    t0 = max(0, n - history)
    if t0 >= steps or n < 0:
        raise ValueError(f"delay n={n} leaves no pair inside windows of {steps} ticks with "
                         f"{history} history ticks")
    h = human_world[:, t0:, :2]
    r = robot_world[:, history + t0 - n: history + steps - n, :2]
    d = np.hypot(h[..., 0] - r[..., 0], h[..., 1] - r[..., 1])
    if d.size == 0:
        raise ValueError("no windows to fit the delay on")
    return float(d.mean()), int(d.size)


def fit_delay_windows(wa: WindowArrays, max_delay: int) -> tuple[int, dict[int, float]]:
    """The paper's ``n`` fitted on windows (pass the *training* windows only).

    ``n`` in ``0..max_delay`` minimising :func:`delay_distance_windows` (ties: the smaller
    ``n``). Returns ``(n, {delay: mean distance [m]})``. ``max_delay`` above
    ``obs_steps - 1 + history`` raises ``ValueError``: such an ``n`` could not be used to
    predict on every window.
    """
    check_max_delay(max_delay, wa)
    if len(wa) == 0:
        raise ValueError("no training windows to fit the delayed-robot baseline on")
    curve = {n: delay_distance_windows(wa.robot_world, wa.human_world, wa.history, n)[0]
             for n in range(max_delay + 1)}
    return min(curve, key=curve.get), curve


def predict_delayed_robot(wa: WindowArrays, n: int) -> np.ndarray:
    """Delayed-robot prediction ``(windows, pred, 3)`` with delay ``n``."""
    return delayed_robot_predict(wa.delayed_robot(n), wa.human_world[:, wa.obs_steps - 1], n)


# --------------------------------------------------------------------------------------
# the two extra baselines
# --------------------------------------------------------------------------------------


def predict_const_velocity(wa: WindowArrays) -> np.ndarray:
    """The last observed world velocity and yaw rate, extrapolated ``(windows, pred, 3)``.

    Velocity = pose step between the last two observed ticks (yaw step wrapped), so on a
    straight walk at constant speed the prediction is exact.
    """
    if wa.obs_steps < 2:
        raise ValueError("constant velocity needs at least 2 observed ticks (obs_steps >= 2)")
    last = wa.human_world[:, wa.obs_steps - 1]
    prev = wa.human_world[:, wa.obs_steps - 2]
    step_xy = last[:, :2] - prev[:, :2]
    step_yaw = wrap_angle(last[:, 2] - prev[:, 2])
    k = np.arange(1, wa.pred_steps + 1, dtype=float)[None, :]
    return np.stack([last[:, None, 0] + k * step_xy[:, None, 0],
                     last[:, None, 1] + k * step_xy[:, None, 1],
                     wrap_angle(last[:, None, 2] + k * step_yaw[:, None])], axis=-1)


def predict_const_relative(wa: WindowArrays) -> np.ndarray:
    """The person's pose relative to the robot at the last observed tick, kept.

    ``compose(robot[t], relative_pose(robot[t0], human[t0]))`` for the predicted ticks t,
    with the known future robot poses. Returns ``(windows, pred, 3)``.
    """
    obs = wa.obs_steps
    robot = wa.robot_window
    offset = relative_pose(robot[:, obs - 1], wa.human_world[:, obs - 1])
    return compose(robot[:, obs:], offset[:, None, :])


# --------------------------------------------------------------------------------------
# fit / predict by name, and the shared evaluation set
# --------------------------------------------------------------------------------------


def fit_baseline(method: str, train: WindowArrays, max_delay: int) -> dict[str, Any]:
    """Fitted state of ``method`` on the training windows (``{}`` for unfitted methods).

    ``delayed_robot``: ``{"n": int, "curve": {delay: mean distance [m]}}``.
    """
    if method == "delayed_robot":
        n, curve = fit_delay_windows(train, max_delay)
        return {"n": n, "curve": curve}
    if method in METHODS:
        return {}
    raise ValueError(f"unknown baseline {method!r}; have {list(METHODS)}")


def predict_baseline(method: str, wa: WindowArrays,
                     fitted: Mapping[str, Any] | None = None) -> np.ndarray:
    """World poses ``(windows, pred, 3)`` of ``method`` (``fitted`` from :func:`fit_baseline`)."""
    if method == "delayed_robot":
        if not fitted or "n" not in fitted:
            raise ValueError("delayed_robot needs the fitted delay: fit_baseline(...)['n']")
        return predict_delayed_robot(wa, int(fitted["n"]))
    if method == "const_velocity":
        return predict_const_velocity(wa)
    if method == "const_relative":
        return predict_const_relative(wa)
    raise ValueError(f"unknown baseline {method!r}; have {list(METHODS)}")
