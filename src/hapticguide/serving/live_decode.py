"""One CDR sample of a logical stream -> the stamp and value :class:`LiveSync` takes.

The decoding is the MCAP ingest's own (:func:`hapticguide.data.ingest.cdr.decode_fixed`
with the columns of :func:`hapticguide.data.ingest.streams.columns`,
:func:`~hapticguide.data.ingest.depth.parse_depth_cdr`, :func:`~hapticguide.data.ingest.depth.to_mm`
and :func:`~hapticguide.data.ingest.depth.downsample`), applied to one message instead of a
channel, so a sample received over DDS becomes exactly the value the sync stage reads from
the same bytes in a recording.
"""

from __future__ import annotations

import struct

import numpy as np

from hapticguide import registry
from hapticguide.data.ingest import cdr
from hapticguide.data.ingest.depth import DepthFormatError, parse_depth_cdr, to_mm
from hapticguide.data.ingest.streams import POSES, columns, supported_types, xyyaw
from hapticguide.serving.depth_kernels import downsample_frame


class SampleError(ValueError):
    """A sample whose bytes do not decode as its stream's type."""


class WireTypeError(ValueError):
    """A topic whose type on the wire is not one its stream can be read from."""


def check_type(stream: str, topic: str, ros_type: str) -> None:
    """Refuse a topic whose type on the wire the ingest cannot read for ``stream``."""
    if ros_type not in supported_types(stream):
        raise WireTypeError(f"topic {topic} ({stream}) has type {ros_type!r} on the wire; "
                        f"supported for {stream}: {supported_types(stream)}")


def frame_types() -> tuple[str, ...]:
    """The message types of the frame modality (depth), empty without one."""
    frames = registry.frame_modality()
    return () if frames is None else tuple(frames.message_types)


def decode_frame(ros_type: str, data: bytes) -> tuple[int, np.ndarray]:
    """``(header stamp ns, (H, W) mm)`` of one depth image at the camera's size.

    Separate from its downsampling so that the node can time the two (``bench_serve``)."""
    try:
        msg = parse_depth_cdr(ros_type, data)
        return msg.stamp_ns, to_mm(ros_type, msg)
    except (DepthFormatError, ValueError, struct.error) as err:
        raise SampleError(f"{ros_type}: {err}") from None


def decode_value(stream: str, ros_type: str, data: bytes) -> tuple[int | None, np.ndarray]:
    """``(header stamp ns or None for unstamped types, value)`` of a sample of a pose, the
    command or a vector modality (module docstring of :func:`decode`)."""
    try:
        stamps, values = cdr.decode_fixed(ros_type, [data])
    except (cdr.CdrLayoutError, ValueError, struct.error) as err:
        raise SampleError(f"{ros_type}: {err}") from None
    v = values[0, list(columns(stream)[ros_type])]
    if stream in POSES:
        v = xyyaw(v[None])[0]
    return (None if stamps is None else int(stamps[0])), v


def decode(stream: str, ros_type: str, data: bytes, depth_size: tuple[int, int]
           ) -> tuple[int | None, np.ndarray]:
    """``(header stamp ns or None for unstamped types, value)`` of one sample.

    Values are in the synced table's units: poses ``(x, y, yaw)``, the command
    ``(v, omega)``, a vector modality its features (haptic ``(r_x, r_y)``), the frame
    modality (depth) ``depth_size`` (width, height) uint16 mm.
    """
    if ros_type in frame_types():
        stamp, mm = decode_frame(ros_type, data)
        return stamp, downsample_frame(mm, depth_size)
    return decode_value(stream, ros_type, data)
