"""The room's walls: clearances, and the robot's escape circles that keep it inside.

The room is the square ``[0, room_m]²``. A body is a disc (the robot's footprint, the
person's torso); its *clearance* is the distance from its edge to the nearest wall, so a
negative clearance is a body in a wall.

Why escape circles (docs/simulator.md, "Walls"): the guide turns no tighter than a
minimum radius, so a pure-pursuit follower aimed at a waypoint near a wall can carry it
past the wall before the turn completes. A robot at pose ``(x, y, yaw)`` that turns at
radius ``R`` to one side runs around a circle centred ``R`` to that side; if that circle,
widened by the footprint, lies inside the room, the robot can keep turning on it for
ever without touching a wall. The follower keeps one such circle open at every command
(:class:`WallGuard`): when its next command would leave none, it turns onto the one it
still has, slowing toward the speed of its tightest turn, until the way ahead is open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hapticguide.config import RobotParams

#: seconds the guard looks ahead along a candidate command (a command period plus the
#: wheels' lag, with room to spare)
GUARD_HORIZON_S = 0.3


def wall_distance(xy: np.ndarray, room_m: float) -> np.ndarray:
    """Distance of each point ``(..., 2)`` to the nearest wall (negative: outside)."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.minimum(xy, room_m - xy).min(axis=-1)


def clearance(xy: np.ndarray, radius: float | np.ndarray, room_m: float) -> np.ndarray:
    """Clearance of discs of ``radius`` centred at ``xy (..., 2)``: wall distance less the
    radius (negative: the body is in a wall)."""
    return wall_distance(xy, room_m) - radius


@dataclass(frozen=True)
class WallGuard:
    """Keeps a turning robot's footprint inside the room (module docstring): its circles
    are the robot's tightest turns (:meth:`RobotParams.turn_radius`), widened by
    ``footprint_radius_m`` and ``wall_buffer_m``."""

    room_m: float
    robot: RobotParams

    def radius(self, v: float) -> float:
        return self.robot.turn_radius(v)

    def circle_open(self, x: float, y: float, yaw: float, side: int, radius: float) -> bool:
        """Whether the circle of ``radius`` to ``side`` (+1 left, -1 right) of the pose,
        widened by the footprint and the buffer, lies inside the room."""
        cx, cy = _centre(x, y, yaw, side, radius)
        reach = radius + self.robot.footprint_radius_m + self.robot.wall_buffer_m
        return reach <= cx <= self.room_m - reach and reach <= cy <= self.room_m - reach

    def open_sides(self, x: float, y: float, yaw: float, v: float) -> list[int]:
        """The sides whose escape circle at speed ``v``'s radius is open, the one whose
        centre is farther from the walls first."""
        r = self.radius(v)
        sides = [s for s in (1, -1) if self.circle_open(x, y, yaw, s, r)]

        def depth(s: int) -> float:  # plain floats: this runs at every command
            cx, cy = _centre(x, y, yaw, s, r)
            return min(cx, cy, self.room_m - cx, self.room_m - cy)
        return sorted(sides, key=depth, reverse=True)

    def check(self, x: float, y: float, yaw: float, v: float, omega: float
              ) -> tuple[float, float] | None:
        """``None`` when the command ``(v, omega)`` keeps an escape circle open
        :data:`GUARD_HORIZON_S` ahead; else the escape command: the tightest turn the
        speed allows onto the open circle (the current pose's), at that speed."""
        t = GUARD_HORIZON_S
        if abs(omega) > 1e-9:
            r = v / omega
            dyaw = omega * t
            px = x + r * (math.sin(yaw + dyaw) - math.sin(yaw))
            py = y - r * (math.cos(yaw + dyaw) - math.cos(yaw))
        else:
            dyaw, px, py = 0.0, x + v * t * math.cos(yaw), y + v * t * math.sin(yaw)
        if self.open_sides(px, py, yaw + dyaw, v):
            return None
        sides = self.open_sides(x, y, yaw, v)
        side = sides[0] if sides else _inward(x, y, yaw, self.room_m)
        r = self.radius(v)
        return v, side * v / r


def _centre(x: float, y: float, yaw: float, side: float, radius: float) -> tuple[float, float]:
    """Centre of the circle of ``radius`` to ``side`` (+1 left, -1 right) of a pose."""
    return x - side * radius * math.sin(yaw), y + side * radius * math.cos(yaw)


def _inward(x: float, y: float, yaw: float, room_m: float) -> int:
    """The side (+1 left, -1 right) toward the room's centre: where to turn when no
    circle is open (the guard was overrun; the physics check reports what follows)."""
    c = room_m / 2
    return 1 if math.cos(yaw) * (c - y) - math.sin(yaw) * (c - x) >= 0 else -1


def turn_clear(x: float, y: float, yaw: float, turn: float, radius: float, margin: float,
               room_m: float, points: int = 8) -> bool:
    """Whether a robot at ``(x, y)`` heading ``yaw`` can turn by ``turn`` (rad, + left) on
    a circle of ``radius`` with every point of the arc at least ``margin`` from the walls:
    the waypoint rule (a turn that cannot be completed inside the room is not chosen)."""
    side = 1.0 if turn >= 0 else -1.0
    cx, cy = _centre(x, y, yaw, side, radius)
    for k in range(1, points + 1):
        a = yaw + turn * k / points
        px, py = cx + side * radius * math.sin(a), cy - side * radius * math.cos(a)
        if min(px, py, room_m - px, room_m - py) < margin:
            return False
    return True
