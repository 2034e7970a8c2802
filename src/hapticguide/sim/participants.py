"""Per-participant traits, drawn once per (seed, participant) from the population ranges.

Keeping traits separate from sessions means every session of one participant shares the
same person (delay, gain, gait, arm), which is what makes the ``unseen`` protocol harder
than ``seen``. A person is not the same every day either: :func:`session_traits` perturbs
the traits of each session by ``population.session_variation`` (relative standard
deviation), so even ``seen`` participants are not exactly repeatable.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from hapticguide.config import PopulationParams


def seed_sequence(seed: int, participant: str, *more: int) -> np.random.SeedSequence:
    """Stable seed from the run seed, a participant id and extra integers.

    ``zlib.crc32`` (not ``hash``) so the value does not change between interpreter runs.
    """
    return np.random.SeedSequence([seed, zlib.crc32(participant.encode()), *more])


@dataclass(frozen=True)
class Participant:
    """One simulated person; units are SI, angles in radians."""

    id: str
    reaction_delay_s: float
    force_gain_m_s_per_n: float
    pace_time_constant_s: float
    pace_adaptation_s: float
    heading_gain_per_s: float
    anticipation_s: float
    max_turn_rate_rad_s: float
    max_speed_m_s: float
    arm_reach_m: float
    hand_lateral_m: float
    step_width_m: float
    yaw_osc_rad: float
    cadence_scale: float
    lean_m_per_n: float
    body_scale: float
    step_time_cv: float
    step_width_sd_m: float
    step_length_cv: float
    pace_noise_m_s: float
    pace_noise_tau_s: float
    turn_noise_rad_s: float
    turn_noise_tau_s: float
    hesitation_probability: float
    hesitation_s: float
    turn_gain_sd: float

    def as_dict(self) -> dict[str, float | str]:
        return asdict(self)


#: Traits drawn in degrees from the population and kept in radians.
DEGREE_TRAITS = {"max_turn_rate_rad_s": "max_turn_rate_deg_s", "yaw_osc_rad": "yaw_osc_deg",
                 "turn_noise_rad_s": "turn_noise_deg_s"}


def draw_participant(participant: str, population: PopulationParams, seed: int) -> Participant:
    """Draw one participant's traits uniformly inside each population range, in the order
    of :class:`Participant`'s fields (a trait added at the end leaves the others as drawn)."""
    rng = np.random.default_rng(seed_sequence(seed, participant, 0))
    traits: dict[str, float] = {}
    for f in fields(Participant):
        if f.name == "id":
            continue
        lo, hi = getattr(population, DEGREE_TRAITS.get(f.name, f.name))
        value = float(rng.uniform(lo, hi))
        traits[f.name] = math.radians(value) if f.name in DEGREE_TRAITS else value
    return Participant(id=participant, **traits)


#: Traits that do not change from day to day (the body itself).
STABLE_TRAITS = ("id", "body_scale")


def session_traits(person: Participant, variation: float,
                   rng: np.random.Generator) -> Participant:
    """The person on the day of one session: every behavioural trait times ``1 + v z``.

    ``z`` is standard normal, clipped to +-2 so a trait keeps its sign; the hand's lateral
    offset, which is negative (right hand), scales the same way.
    """
    names = [f.name for f in fields(person) if f.name not in STABLE_TRAITS]
    z = np.clip(rng.standard_normal(len(names)), -2.0, 2.0)
    day = {n: getattr(person, n) * (1.0 + variation * float(k))
           for n, k in zip(names, z, strict=True)}
    day["hesitation_probability"] = min(day["hesitation_probability"], 1.0)
    return replace(person, **day)
