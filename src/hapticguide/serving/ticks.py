"""The tick: one 4 Hz sample of a stream, the unit the serving layer passes around.

:class:`hapticguide.serving.live_sync.LiveSync` makes ticks from raw messages,
:func:`hapticguide.serving.replay.ticks_of` from a synced table, and
:class:`hapticguide.serving.predictor.Predictor` consumes them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Tick:
    """One 4 Hz sample of a session, as a synced table row holds it (data/README.md).

    The optional streams are those of :mod:`hapticguide.registry`: ``vectors`` maps each
    declared vector modality's letter to its features on the tick (``None``: the tick has
    none; haptic ``H``: ``(2,)`` r_x, r_y [m] in the device frame), and ``frame`` is the
    frame modality's image (depth)."""

    t_ns: int
    robot: np.ndarray  # (3,) world x, y [m], yaw [rad]
    human: np.ndarray  # (3,) world x, y, yaw
    wheels: np.ndarray  # (2,) v_l, v_r [m/s]
    #: vector modality letter -> its features (``m.features``), ``None`` where absent
    vectors: Mapping[str, np.ndarray | None] = field(default_factory=dict)
    frame: np.ndarray | None = None  # (height, width) uint16 mm, at the VAE's input size
