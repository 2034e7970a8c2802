"""Stepping gait: the torso moves over discrete foot placements (linear inverted pendulum).

The force-driven walk of :mod:`hapticguide.sim.physics` gives the path of the centre of
mass along the walking direction. Sideways, the body is a linear inverted pendulum over the
stance foot: with ``y`` the lateral offset of the centre of mass from the path (left
positive) and ``p`` that of the stance foot,

    y'' = omega^2 (y - p),   omega = sqrt(g / z_c),   z_c = 0.95 m x body scale,

so the torso sways toward the stance foot and back, and how far it sways over a step is
fixed by where the foot landed. ``p`` is the foot's lateral offset from the path when it
lands, held for the step: the pendulum lives in the path's frame, which turns with the
walk, and is integrated in closed form (``cosh``/``sinh`` per physics step), so the step
planner below predicts it exactly. Each step is planned when the swing foot lifts off:

* its duration ``T`` is the cadence of the current pace (1.1 steps/s at 0.3 m/s ... 1.8 at
  1 m/s, times the participant's cadence scale) times ``1 + step_time_cv z``;
* its lateral placement is the capture-point rule that returns the sway to the periodic
  orbit of half step width ``b`` in one step (``xi`` the capture point ``y + y'/omega`` at
  landing, ``E = exp(omega T)``, ``xi_end = -s b tanh(omega T / 2)`` for a foot on side
  ``s``): ``p = (xi E - xi_end) / (E - 1)``. The landing capture point is re-predicted at
  every physics step of the swing (people correct their foot placement late in the swing),
  so the foot lands where the body's state at landing needs it;
* the body does not pivot exactly over the foot: during each stance the centre of pressure
  is off by ``step_width_sd z / (E - 1)`` (ankle and hip corrections), which moves the
  capture point by about ``step_width_sd z`` over the step. The next placement corrects it,
  so the step width varies by about ``step_width_sd`` from step to step, and where a foot
  lands reveals the sway of the step that follows;
* it lands half a step length ahead of the centre of mass, the step length being
  ``v T (1 + step_length_cv z)``; a longer step than intended speeds the walk up by
  ``STEP_LENGTH_PACE`` of that relative excess (and a shorter one slows it).

The swing foot travels from lift-off to its planned landing point in the world (the path
predicted along the current turn, smooth in time, lifted ``FOOT_LIFT_M`` at mid-swing), so
a camera that sees the feet sees the next step coming a
step before the torso follows it. Below ``WALK_OFF_M_S`` the person stands on both feet and
the centre of mass settles between them; walking starts again above ``WALK_ON_M_S``.
"""

from __future__ import annotations

import math

import numpy as np

from hapticguide.sim.intent import STEP_LENGTH, STEP_TIME, STEP_WIDTH, PersonNoise
from hapticguide.sim.participants import Participant

GRAVITY_M_S2 = 9.81
COM_HEIGHT_M = 0.95  # centre of mass above the floor, times the body scale
FOOT_LIFT_M = 0.06  # swing-foot clearance at mid-swing
STEP_LENGTH_PACE = 0.5  # relative pace change per relative step-length excess
WALK_ON_M_S, WALK_OFF_M_S = 0.12, 0.08  # start / stop stepping (hysteresis)
SETTLE_S = 0.4  # time constant of the centre of mass settling while standing
LEFT, RIGHT = 0, 1


def step_time_s(person: Participant, v: float) -> float:
    """Nominal duration of one step at walking speed ``v`` (cadence grows with speed)."""
    return 1.0 / (person.cadence_scale * min(max(1.1 + (v - 0.3), 0.8), 2.0))


class SteppingGait:
    """Lateral centre-of-mass motion and foot positions of one person (module docstring)."""

    def __init__(self, person: Participant, noise: PersonNoise, x: float, y: float, yaw: float):
        self.p, self.noise = person, noise
        self.omega = math.sqrt(GRAVITY_M_S2 / (COM_HEIGHT_M * person.body_scale))
        self.b = person.step_width_m / 2
        self.lat = self.lat_v = 0.0  # lateral offset of the centre of mass and its rate
        self.placement = np.array([self.b, -self.b])  # lateral offset of each foot at landing
        left = np.array([-math.sin(yaw), math.cos(yaw)])
        self.feet = np.zeros((2, 3))  # world positions (rendering)
        self.feet[LEFT, :2] = (x, y) + self.b * left
        self.feet[RIGHT, :2] = (x, y) - self.b * left
        self.stance: int | None = None  # None: standing on both feet
        self.tau = self.T = self.T_next = 0.0
        self.steps = 0
        self._lift = self._land = self._land_left = np.zeros(2)
        self.pivot_error = 0.0
        self._length_z = 0.0

    @property
    def phase(self) -> float:
        """Stride phase (rad): pi per step, so ``sin(phase)`` has the stride period."""
        return math.pi * (self.steps + (self.tau / self.T if self.T else 0.0))

    def _swing(self) -> int:
        return RIGHT if self.stance == LEFT else LEFT

    def _plan(self, i: int, x: float, y: float, yaw: float, v: float, turn: float) -> None:
        """Lift the swing foot: draw this step's timing, length and pivot error, and the
        longitudinal landing point (the path predicted along the current turn)."""
        z = self.noise.normal[i]
        p = self.p
        nominal = step_time_s(p, v)
        self.T_next = nominal * min(max(1.0 + p.step_time_cv * z[STEP_TIME], 0.6), 1.4)
        self.pivot_error = p.step_width_sd_m * z[STEP_WIDTH] / (math.exp(self.omega * self.T) - 1)
        self._length_z = z[STEP_LENGTH]
        length = v * nominal * (1.0 + p.step_length_cv * self._length_z)
        mid, end = yaw + turn * self.T / 2, yaw + turn * self.T
        fwd = np.array([math.cos(end), math.sin(end)])
        self._land = (np.array([x, y]) + v * self.T * np.array([math.cos(mid), math.sin(mid)])
                      + fwd * (0.5 * length))
        self._land_left = np.array([-fwd[1], fwd[0]])
        self._lift = self.feet[self._swing(), :2].copy()

    def _placement(self) -> float:
        """Lateral placement that returns the capture point to the orbit one step after
        landing, predicted from the present state and the time left in this step."""
        side = 1.0 if self._swing() == LEFT else -1.0
        p_stance = self.placement[self.stance]
        xi = self.lat + self.lat_v / self.omega
        xi_land = p_stance + (xi - p_stance) * math.exp(self.omega * max(self.T - self.tau, 0.0))
        e = math.exp(self.omega * self.T_next)
        xi_end = -side * self.b * math.tanh(self.omega * self.T_next / 2)
        return (xi_land * e - xi_end) / (e - 1)

    def _pendulum(self, p_stance: float, dt: float) -> None:
        """Exact solution of ``y'' = omega^2 (y - p)`` over ``dt``."""
        w = self.omega
        c, s = math.cosh(w * dt), math.sinh(w * dt)
        d = self.lat - p_stance
        self.lat = p_stance + d * c + self.lat_v / w * s
        self.lat_v = d * w * s + self.lat_v * c

    def update(self, i: int, dt: float, x: float, y: float, yaw: float, v: float,
               turn: float) -> float:
        """Advance one physics step on the walking path ``(x, y, yaw)`` at speed ``v``
        turning at ``turn`` rad/s.

        Returns the pace change (m/s) of a step that just landed longer or shorter than
        intended, 0 otherwise.
        """
        if self.stance is None:
            mid = float(self.placement.mean())
            self.lat += (mid - self.lat) * dt / SETTLE_S
            self.lat_v = 0.0
            if v < WALK_ON_M_S:
                return 0.0
            # push off into the periodic orbit: stance on the left foot, moving toward it
            self.stance, self.tau = LEFT, 0.0
            self.lat = float(self.placement.mean())
            self.placement[LEFT] = self.lat + self.b
            self.T = step_time_s(self.p, v)
            self.lat_v = self.b * self.omega * math.tanh(self.omega * self.T / 2)
            self._plan(i, x, y, yaw, v, turn)
        self.tau += dt
        self._pendulum(self.placement[self.stance] + self.pivot_error, dt)
        swing = self._swing()
        placement = self._placement()
        target = self._land + self._land_left * placement
        s = min(self.tau / self.T, 1.0)
        self.feet[swing, :2] = self._lift + (target - self._lift) * (s * s * (3 - 2 * s))
        self.feet[swing, 2] = FOOT_LIFT_M * math.sin(math.pi * s)
        if self.tau < self.T:
            return 0.0
        # landing: the swing foot becomes the stance foot
        self.feet[swing] = (*target, 0.0)
        self.placement[swing] = placement
        self.stance, self.tau, self.T = swing, self.tau - self.T, self.T_next
        self.steps += 1
        kick = STEP_LENGTH_PACE * self.p.step_length_cv * self._length_z * v
        if v < WALK_OFF_M_S:
            self.stance, self.tau, self.pivot_error = None, 0.0, 0.0
        else:
            self._plan(i, x, y, yaw, v, turn)
        return kick
