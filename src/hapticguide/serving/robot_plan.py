"""A robot plan without a planner: the current wheel speeds held for the next 3 s.

The model decodes with the robot's motion over the ``pred_steps`` ticks ahead. A robot
with a planner knows it; without one, ``hapticguide serve --plan hold`` assumes the robot
keeps its current command, so a prediction can be published at the tick itself instead of
3 s later (``--plan recorded``, the robot's actual motion, as ``hapticguide predict``
uses). The poses follow the differential drive's exact arcs at constant ``v`` and
``omega`` (the inverse of :func:`hapticguide.data.ingest.sync.wheel_speeds`).
"""

from __future__ import annotations

import numpy as np

from hapticguide.geometry import wrap_angle
from hapticguide.serving.predictor import RobotPlan
from hapticguide.serving.ticks import Tick

_STRAIGHT = 1e-9  # |omega| [rad/s] below which the arc is a straight line


def hold_plan(tick: Tick, steps: int, tick_s: float, wheel_base_m: float) -> RobotPlan:
    """The robot's poses on the ``steps`` ticks after ``tick`` if its wheels keep
    ``tick.wheels``."""
    v_l, v_r = (float(w) for w in tick.wheels)
    v, omega = (v_l + v_r) / 2, (v_r - v_l) / wheel_base_m
    x0, y0, yaw0 = (float(p) for p in tick.robot)
    t = tick_s * np.arange(1, steps + 1)
    yaw = yaw0 + omega * t
    if abs(omega) < _STRAIGHT:
        x, y = x0 + v * t * np.cos(yaw0), y0 + v * t * np.sin(yaw0)
    else:
        r = v / omega
        x, y = x0 + r * (np.sin(yaw) - np.sin(yaw0)), y0 - r * (np.cos(yaw) - np.cos(yaw0))
    return RobotPlan(np.column_stack([x, y, wrap_angle(yaw)]), np.tile([v_l, v_r], (steps, 1)))
