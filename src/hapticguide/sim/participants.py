"""Per-participant traits, drawn once per (seed, participant) from the population ranges.

Keeping traits separate from sessions means every session of one participant shares the
same person (delay, gain, gait, arm), which is what makes the ``unseen`` protocol harder
than ``seen``.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import asdict, dataclass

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
    sway_pp_m: float
    yaw_osc_rad: float
    cadence_scale: float
    lean_m_per_n: float
    body_scale: float

    def as_dict(self) -> dict[str, float | str]:
        return asdict(self)


def draw_participant(participant: str, population: PopulationParams, seed: int) -> Participant:
    """Draw one participant's traits uniformly inside each population range."""
    rng = np.random.default_rng(seed_sequence(seed, participant, 0))

    def u(r: tuple[float, float]) -> float:
        return float(rng.uniform(r[0], r[1]))

    p = population
    return Participant(
        id=participant,
        reaction_delay_s=u(p.reaction_delay_s),
        force_gain_m_s_per_n=u(p.force_gain_m_s_per_n),
        pace_time_constant_s=u(p.pace_time_constant_s),
        pace_adaptation_s=u(p.pace_adaptation_s),
        heading_gain_per_s=u(p.heading_gain_per_s),
        anticipation_s=u(p.anticipation_s),
        max_turn_rate_rad_s=math.radians(u(p.max_turn_rate_deg_s)),
        max_speed_m_s=u(p.max_speed_m_s),
        arm_reach_m=u(p.arm_reach_m),
        hand_lateral_m=u(p.hand_lateral_m),
        sway_pp_m=u(p.sway_pp_m),
        yaw_osc_rad=math.radians(u(p.yaw_osc_deg)),
        cadence_scale=u(p.cadence_scale),
        lean_m_per_n=u(p.lean_m_per_n),
        body_scale=u(p.body_scale),
    )
