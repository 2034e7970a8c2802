"""What a person intends and no sensor shows: drifting preferences, hesitations, turn errors.

A blindfolded follower is not a deterministic function of the guide's path. On top of the
force-driven walk (:mod:`hapticguide.sim.physics`) three kinds of intent noise act:

* **Preferences that drift**: an Ornstein-Uhlenbeck process on the preferred pace (m/s)
  and one on the preferred turn rate (rad/s), with per-participant standard deviation and
  time constant: ``du = -u dt / tau + sigma sqrt(2 dt / tau) dW``.
* **Hesitations**: when the felt force announces a change (the handle swings sideways: a
  turn begins; the handle pushes back hard: the guide slows or stops), the person
  hesitates with a per-participant probability, walking at a fraction of the intended pace
  for a while. The cues are the felt bearing and longitudinal force smoothed over
  ``CUE_FILTER_S`` (the handle rides at its workspace stop much of the time, so the raw
  force swings by tens of newtons within a step), with hysteresis: a cue fires once and
  re-arms only after it has faded.
* **Over- and under-turning**: each turn onset draws a gain on the heading response,
  ``1 + turn_gain_sd * z``, kept until the next onset.

Every random number a person uses comes from one :class:`PersonNoise` table with a row per
physics step, drawn from the person's own generator (the robot's path uses another). So
``noise.branch(i, rng)`` gives a person who is identical up to step ``i`` and free after:
the same robot path and observed past, a different future. That is how the calibration
measures the intrinsic uncertainty of the future, model-free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hapticguide.sim.participants import Participant

#: Columns of :attr:`PersonNoise.normal` (standard normal draws, one row per physics step).
PACE, HEADING, TURN_GAIN, STEP_TIME, STEP_WIDTH, STEP_LENGTH = range(6)
#: Columns of :attr:`PersonNoise.uniform` (U(0, 1) draws).
HESITATE, HESITATION_LENGTH = range(2)

HESITATION_PACE = 0.3  # fraction of the intended pace while hesitating
CUE_FILTER_S = 0.3  # smoothing of the felt cues
TURN_ONSET_RAD = 0.2  # smoothed felt handle bearing at which a turn is noticed
TURN_RESET_RAD = 0.08  # ... and below which the next turn can be noticed
STOP_ONSET_N = -25.0  # smoothed longitudinal force (a push) at which a slow-down is noticed
STOP_RESET_N = 0.0  # ... and above which (a pull again) the next one can be


@dataclass(frozen=True)
class PersonNoise:
    """Pre-drawn random numbers of one person's walk, a row per physics step."""

    normal: np.ndarray  # (n, 6)
    uniform: np.ndarray  # (n, 2)

    @classmethod
    def draw(cls, rng: np.random.Generator, n: int) -> PersonNoise:
        return cls(rng.standard_normal((n, 6)), rng.random((n, 2)))

    def branch(self, step: int, rng: np.random.Generator) -> PersonNoise:
        """The same draws before ``step``, fresh ones from ``rng`` from ``step`` on."""
        fresh = PersonNoise.draw(rng, len(self.normal) - step)
        return PersonNoise(np.concatenate([self.normal[:step], fresh.normal]),
                           np.concatenate([self.uniform[:step], fresh.uniform]))


class Intent:
    """The intent state of one person during one session, stepped at the physics rate."""

    def __init__(self, person: Participant, noise: PersonNoise, dt: float):
        self.p, self.noise, self.dt = person, noise, dt
        self.pace = 0.0  # OU offsets of the preferred pace (m/s) and turn rate (rad/s)
        self.turn = 0.0
        self.turn_gain = 1.0
        self.hesitate_until = -math.inf
        self._turn_armed = self._stop_armed = True
        self._bearing = self._f_long = 0.0

    def _ou(self, u: float, sigma: float, tau: float, z: float) -> float:
        return u - u * self.dt / tau + sigma * math.sqrt(2 * self.dt / tau) * z

    def step(self, i: int, t: float, bearing: float, f_long: float) -> None:
        """Advance the preferences and react to the felt cues of physics step ``i``."""
        z, u = self.noise.normal[i], self.noise.uniform[i]
        p = self.p
        self.pace = self._ou(self.pace, p.pace_noise_m_s, p.pace_noise_tau_s, z[PACE])
        self.turn = self._ou(self.turn, p.turn_noise_rad_s, p.turn_noise_tau_s, z[HEADING])
        a = self.dt / CUE_FILTER_S
        self._bearing += (bearing - self._bearing) * a
        self._f_long += (f_long - self._f_long) * a
        onset = False
        if self._turn_armed and abs(self._bearing) > TURN_ONSET_RAD:
            self._turn_armed, onset = False, True
            self.turn_gain = max(0.3, 1.0 + p.turn_gain_sd * z[TURN_GAIN])
        elif abs(self._bearing) < TURN_RESET_RAD:
            self._turn_armed = True
        if self._stop_armed and self._f_long < STOP_ONSET_N:
            self._stop_armed, onset = False, True
        elif self._f_long > STOP_RESET_N:
            self._stop_armed = True
        if onset and t >= self.hesitate_until and u[HESITATE] < p.hesitation_probability:
            self.hesitate_until = t + p.hesitation_s * (0.5 + u[HESITATION_LENGTH])

    def pace_factor(self, t: float) -> float:
        """Share of the intended pace the person walks at (below 1 while hesitating)."""
        return HESITATION_PACE if t < self.hesitate_until else 1.0
