"""Vectorised CDR decoding of fixed-layout ROS 2 messages.

Pose, twist, point and vector messages are a header (two integers and a frame-id string)
followed by float64 fields. Once the string lengths are known, every float sits at a fixed
byte offset, so a whole channel is decoded with one ``numpy`` view instead of one Python
object per message. Messages are grouped by their string lengths (normally one group per
channel); each group's layout is computed once from its first message and checked on all.

Only the fields the pipeline uses are returned; anything else (covariances) is skipped by
offset. Types not listed here fall back to the generic ``mcap_ros2`` decoder.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Field layout of each type: HEADER = std_msgs/Header, STRING = a string, ("d", n) = n
# float64.
# ``take`` lists the float64 indices (counting all float64 fields in order) to return.
HEADER, STRING = "header", "string"
_POSE7 = ("d", 7)


@dataclass(frozen=True)
class Layout:
    fields: tuple
    take: tuple[int, ...]
    stamped: bool


LAYOUTS: dict[str, Layout] = {
    # x, y, qx, qy, qz, qw
    "geometry_msgs/msg/PoseStamped": Layout((HEADER, _POSE7), (0, 1, 3, 4, 5, 6), True),
    "geometry_msgs/msg/PoseWithCovarianceStamped": Layout(
        (HEADER, _POSE7, ("d", 36)), (0, 1, 3, 4, 5, 6), True),
    "nav_msgs/msg/Odometry": Layout(
        (HEADER, STRING, _POSE7, ("d", 36), ("d", 6), ("d", 36)), (0, 1, 3, 4, 5, 6, 43, 48),
        True),
    "geometry_msgs/msg/TransformStamped": Layout((HEADER, STRING, _POSE7),
                                                 (0, 1, 3, 4, 5, 6), True),
    # v, omega
    "geometry_msgs/msg/Twist": Layout((("d", 6),), (0, 5), False),
    "geometry_msgs/msg/TwistStamped": Layout((HEADER, ("d", 6)), (0, 5), True),
    # x, y
    "geometry_msgs/msg/PointStamped": Layout((HEADER, ("d", 3)), (0, 1), True),
    "geometry_msgs/msg/Vector3Stamped": Layout((HEADER, ("d", 3)), (0, 1), True),
}
# Odometry serves both as a pose (first six) and as a command (last two: twist linear.x,
# angular.z); callers slice what they need.


class CdrLayoutError(ValueError):
    """A message whose bytes do not fit its declared type."""


def _align(pos: int, size: int) -> int:
    return (pos + size - 1) // size * size


def _offsets(layout: Layout, msg: bytes) -> tuple[list[int], list[int], int]:
    """Float64 offsets, the offsets of string-length fields, and the minimum message size."""
    if len(msg) < 4 or msg[1] not in (0, 1):
        raise CdrLayoutError("missing or unknown CDR encapsulation header")
    pos, floats, strlens = 0, [], []
    body = memoryview(msg)[4:]

    def string(p: int) -> int:
        p = _align(p, 4)
        strlens.append(p)
        n = int.from_bytes(body[p:p + 4], "little" if msg[1] == 1 else "big")
        return p + 4 + n

    for f in layout.fields:
        if f == HEADER:
            pos = string(pos + 8)  # sec, nanosec, frame_id
        elif f == STRING:
            pos = string(pos)
        else:
            pos = _align(pos, 8)
            floats += [pos + 8 * i for i in range(f[1])]
            pos += 8 * f[1]
    if pos > len(body):
        raise CdrLayoutError(f"message of {len(msg)} bytes is shorter than its layout")
    return floats, strlens, pos


def decode_fixed(msg_type: str, datas: list[bytes]) -> tuple[np.ndarray | None, np.ndarray]:
    """Header stamps (ns, or ``None`` for unstamped types) and the selected float fields."""
    layout = LAYOUTS[msg_type]
    n = len(datas)
    stamps = np.zeros(n, np.int64) if layout.stamped else None
    values = np.zeros((n, len(layout.take)))
    lengths = np.fromiter(map(len, datas), np.int64, n)
    for length in np.unique(lengths):
        idx = np.flatnonzero(lengths == length)
        group = datas if idx.size == n else [datas[i] for i in idx.tolist()]
        first = group[0]
        floats, strlens, _ = _offsets(layout, first)
        buf = np.frombuffer(b"".join(group), np.uint8).reshape(idx.size, -1)
        body = buf[:, 4:]
        little = first[1] == 1
        if np.any(buf[:, 1] != first[1]):
            raise CdrLayoutError("mixed endianness within one channel")
        u32, f64, i32 = ("<u4", "<f8", "<i4") if little else (">u4", ">f8", ">i4")
        for p in strlens:  # same total length, but are the strings the same length too?
            col = body[:, p:p + 4].copy().view(u32)[:, 0]
            if np.any(col != col[0]):
                raise CdrLayoutError("string lengths differ within a same-size group")
        if stamps is not None:
            sec = body[:, 0:4].copy().view(i32)[:, 0].astype(np.int64)
            nsec = body[:, 4:8].copy().view(u32)[:, 0].astype(np.int64)
            stamps[idx] = sec * 1_000_000_000 + nsec
        for j, k in enumerate(layout.take):
            p = floats[k]
            values[idx, j] = body[:, p:p + 8].copy().view(f64)[:, 0]
    return stamps, values
