"""File schemas of the pipeline's tabular artefacts, written down once.

Every stage that writes or reads these files uses the objects here, and ``data/README.md``
describes the same columns for people opening the files with pandas or pyarrow.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pyarrow as pa

from hapticguide import registry

# --- synced session: data/synced/<participant>/<session>.parquet -------------------------
# One row per valid 250 ms tick; ticks inside gaps are absent, and ``segment`` changes
# across every gap, so consecutive rows of one segment are exactly one tick apart.
POSE_COLUMNS = ("robot_x", "robot_y", "robot_yaw", "human_x", "human_y", "human_yaw")
REQUIRED_FIELDS = [
    pa.field("t_ns", pa.int64(), nullable=False),  # tick time on the session clock, ns
    pa.field("segment", pa.int32(), nullable=False),  # contiguous run id, 0, 1, ...
    *(pa.field(c, pa.float64(), nullable=False) for c in POSE_COLUMNS),  # world, m / rad
    pa.field("v_l", pa.float64(), nullable=False),  # left wheel speed from the command, m/s
    pa.field("v_r", pa.float64(), nullable=False),  # right wheel speed, m/s
]
SYNCED_META_KEYS = ("participant", "session", "source", "raw_file", "tick_hz",
                    "depth_width", "depth_height")


def synced_schema(depth_width: int, depth_height: int, metadata: dict[str, str]) -> pa.Schema:
    """Synced-session schema: the required columns, then per declared modality
    (:mod:`hapticguide.registry`) its features (vector streams: nullable float64, null
    where the tick has no sample; the haptic end effector ``r_x, r_y`` in the device frame,
    m), then the frame stream's ``<key>_t_ns`` (the stamp of the frame used, null: none
    near) and ``<key>``, a row-major (height x width) uint16 mm frame (depth)."""
    fields = list(REQUIRED_FIELDS)
    fields += [pa.field(c, pa.float64()) for m in registry.vector_modalities()
               for c in m.features]
    frames = registry.frame_modality()
    if frames is not None:
        fields += [pa.field(frames.window_column, pa.int64()),
                   pa.field(frames.key, pa.list_(pa.uint16(), depth_width * depth_height))]
    return pa.schema(fields, metadata={k.encode(): str(v).encode()
                                       for k, v in metadata.items()})


# --- predictions: data/predictions/<protocol>/<method>/fold-<k>.parquet -----------------
# One row per test window; every method (GRU variants, baselines) writes the same columns,
# so the report computes all metrics from these files alone.
def predictions_schema(pred_steps: int, metadata: dict[str, str] | None = None,
                       spread: bool = False) -> pa.Schema:
    """Predicted and true world poses (x, y, yaw; m, rad) of the ``pred_steps`` future
    ticks; with ``spread``, the predicted Gaussian of each tick too: the world-frame
    position covariance (``cov``: xx, xy, yx, yy per tick, m²) and the heading's standard
    deviation (``yaw_sd``, rad)."""
    fields = [
        pa.field("participant", pa.string(), nullable=False),
        pa.field("session", pa.string(), nullable=False),
        pa.field("start_t_ns", pa.int64(), nullable=False),  # the window's first tick
        pa.field("t_ns", pa.list_(pa.int64(), pred_steps), nullable=False),  # predicted ticks
        pa.field("pred", pa.list_(pa.float64(), pred_steps * 3), nullable=False),
        pa.field("true", pa.list_(pa.float64(), pred_steps * 3), nullable=False),
    ]
    if spread:
        fields += [pa.field("cov", pa.list_(pa.float64(), pred_steps * 4), nullable=False),
                   pa.field("yaw_sd", pa.list_(pa.float64(), pred_steps), nullable=False)]
    return pa.schema(fields, metadata={k.encode(): str(v).encode()
                                       for k, v in (metadata or {}).items()})


PREDICTION_META_KEYS = ("protocol", "fold", "method", "pred_steps")


def latents_schema(latent_dim: int, metadata: Mapping[str, Any] | None = None) -> pa.Schema:
    """Schema of ``<latents_dir>/<protocol>/fold-<fold>.parquet`` (the ``latents`` stage:
    :mod:`hapticguide.pipeline.depth_latents`)."""
    return pa.schema([
        pa.field("participant", pa.string(), nullable=False),
        pa.field("session", pa.string(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
        pa.field("depth_t_ns", pa.int64(), nullable=False),
        pa.field("z", pa.list_(pa.float32(), latent_dim), nullable=False),
    ], metadata={k.encode(): str(v).encode() for k, v in (metadata or {}).items()})
