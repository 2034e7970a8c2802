"""The tick: one 4 Hz sample of a stream, the unit the serving layer passes around.

:class:`hapticguide.serving.live_sync.LiveSync` makes ticks from raw messages,
:func:`hapticguide.serving.replay.ticks_of` from a synced table, and
:class:`hapticguide.serving.predictor.Predictor` consumes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tick:
    """One 4 Hz sample of a session, as a synced table row holds it (data/README.md)."""

    t_ns: int
    robot: np.ndarray  # (3,) world x, y [m], yaw [rad]
    human: np.ndarray  # (3,) world x, y, yaw
    wheels: np.ndarray  # (2,) v_l, v_r [m/s]
    haptic: np.ndarray | None = None  # (2,) r_x, r_y [m] in the device frame
    depth: np.ndarray | None = None  # (height, width) uint16 mm, at the VAE's input size
