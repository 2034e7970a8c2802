"""Read the logical streams of one MCAP session through a topic map.

A *logical stream* is what the pipeline needs (robot pose, human pose, robot command,
haptic position, depth); the topic map in ``params.yaml`` (``ingest.topics``) says which
topic carries it, and the message type is read from the file.

Pose, command and haptic channels are collected as raw bytes during one pass
(:mod:`hapticguide.data.ingest.mcap_scan`) and decoded per channel with one vectorised view
(:mod:`hapticguide.data.ingest.cdr`). Depth frames are decoded and shrunk to the VAE input size
as they are read, so memory per session stays bounded.

Stamps: the header stamp where the type has one (``time_source: header``), else, or with
``time_source: log``, the MCAP log time. Streams are returned in file order with exact
duplicate stamps and non-finite samples dropped; both are counted, and so are arrivals out
of stamp order (the synchronizer sorts within clock epochs).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from hapticguide import registry
from hapticguide.data.ingest import cdr
from hapticguide.data.ingest.depth import DepthFormatError, Downsampler, parse_depth_cdr, to_mm
from hapticguide.data.ingest.mcap_scan import Damage, NotMcapError, scan
from hapticguide.geometry import quaternion_to_yaw


class IngestError(ValueError):
    """A session that cannot be ingested; the message names the file and the problem."""

    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = str(path), problem


# required stream -> {message type: columns of cdr.decode_fixed's output to keep}
_POSE = (0, 1, 2, 3, 4, 5)  # x, y, qx, qy, qz, qw
_POSE_TYPES = {t: _POSE for t in (
    "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Odometry", "geometry_msgs/msg/TransformStamped")}
REQUIRED_COLUMNS: dict[str, dict[str, tuple[int, ...]]] = {
    "robot_pose": _POSE_TYPES, "human_pose": _POSE_TYPES,
    "robot_cmd": {"geometry_msgs/msg/Twist": (0, 1), "geometry_msgs/msg/TwistStamped": (0, 1),
                  "nav_msgs/msg/Odometry": (6, 7)},  # v, omega
}
REQUIRED = tuple(REQUIRED_COLUMNS)
POSES = ("robot_pose", "human_pose")  #: the required streams that carry a pose


def columns(stream: str) -> dict[str, tuple[int, ...]]:
    """Message type -> decoded columns kept, of a required stream or a declared modality."""
    return REQUIRED_COLUMNS.get(stream) or dict(registry.by_key(stream).message_types)


def stream_names() -> tuple[str, ...]:
    """The required streams, then every declared modality's."""
    return (*REQUIRED, *(m.key for m in registry.modalities()))


def supported_types(stream: str) -> list[str]:
    return sorted(columns(stream))


def is_frames(stream: str) -> bool:
    """Whether ``stream`` carries images (decoded as depth frames, not fixed layouts)."""
    return stream not in REQUIRED_COLUMNS and registry.by_key(stream).frames


@dataclass
class Stream:
    """One logical stream of a session, sorted by stamp."""

    name: str
    topic: str
    msg_type: str
    t_ns: np.ndarray  # (n,) int64
    values: np.ndarray  # (n, k) float64; depth: (n, h, w) uint16 mm
    seq: np.ndarray  # (n,) position of each message in the file (arrival order)
    received: int = 0  # messages read from the file
    reordered: int = 0  # arrivals out of stamp order (fixed by sorting)
    duplicates: int = 0  # exact duplicate stamps dropped
    nonfinite: int = 0  # NaN/inf samples dropped

    @property
    def rate_hz(self) -> float:
        if self.t_ns.size < 2:
            return float("nan")
        return float(1e9 / np.median(np.diff(self.t_ns)))

    def summary(self) -> dict:
        dt = np.diff(self.t_ns) / 1e9
        return {
            "topic": self.topic, "type": self.msg_type, "received": self.received,
            "kept": int(self.t_ns.size),
            "rate_hz": round(self.rate_hz, 3) if np.isfinite(self.rate_hz) else None,
            "jitter_ms": round(float(np.std(dt) * 1e3), 3) if dt.size else None,
            "max_gap_s": round(float(dt.max()), 3) if dt.size else None,
            "reordered": self.reordered, "duplicates": self.duplicates,
            "nonfinite": self.nonfinite,
        }


@dataclass
class SessionStreams:
    path: Path
    streams: dict[str, Stream]
    metadata: dict[str, dict[str, str]]
    damage: Damage = field(default_factory=Damage)


def channel_types(path: Path) -> dict[str, tuple[str, str]]:
    """Topic -> (schema name, message encoding), from the summary or, if absent, a scan."""
    try:
        with path.open("rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:
        summary = None
    if summary is None:
        try:
            res = scan(path, {})
        except NotMcapError as err:
            raise IngestError(path, str(err)) from None
        schemas, channels = res.schemas, res.channels
    else:
        schemas, channels = summary.schemas, summary.channels
    return {c.topic: (schemas[c.schema_id].name if c.schema_id in schemas else "",
                      c.message_encoding) for c in channels.values()}


def _check_mapping(path: Path, present: dict[str, tuple[str, str]],
                   topics: dict[str, str | None]) -> dict[str, str]:
    wanted: dict[str, str] = {}
    for name in stream_names():
        topic = topics.get(name)
        if not topic or topic not in present:
            if name in REQUIRED:
                raise IngestError(path, f"required stream {name!r} (topic {topic!r}) is missing;"
                                        f" topics present: {sorted(present)}")
            continue
        msg_type, encoding = present[topic]
        if encoding != "cdr":
            raise IngestError(path, f"topic {topic} ({name}) has message encoding "
                                    f"{encoding!r}; supported: 'cdr' (ROS 2)")
        if msg_type not in supported_types(name):
            raise IngestError(path, f"topic {topic} ({name}) has type {msg_type!r}; "
                                    f"supported for {name}: {supported_types(name)}")
        wanted[name] = topic
    return wanted


def _finish(name: str, topic: str, msg_type: str, t: np.ndarray, values: np.ndarray,
            seq: np.ndarray) -> Stream:
    """Drop non-finite samples and duplicate stamps, count each; keep file order.

    Sorting by stamp is left to the consumer, which first splits at clock jumps (a stamp
    far behind the ones before it in file order), where sorting would interleave epochs.
    """
    received = t.size
    finite = np.isfinite(values.reshape(values.shape[0], -1)).all(axis=1) if values.size else \
        np.ones(t.size, bool)
    t, values, seq = t[finite], values[finite], seq[finite]
    reordered = int(np.sum(np.diff(t) < 0)) if t.size > 1 else 0
    _, first = np.unique(t, return_index=True)
    keep = np.zeros(t.size, bool)
    keep[first] = True
    return Stream(name, topic, msg_type, t[keep], values[keep], seq[keep], received=received,
                  reordered=reordered, duplicates=int((~keep).sum()),
                  nonfinite=int((~finite).sum()))


def read_streams(path: Path, topics: dict[str, str | None], time_source: str = "header",
                 depth_size: tuple[int, int] = (64, 48)) -> SessionStreams:
    """Decode the mapped topics of ``path`` (``depth_size`` = width, height)."""
    path = Path(path)
    present = channel_types(path)
    wanted = _check_mapping(path, present, topics)
    # per topic of the small messages: file positions, log times, payloads
    raw: dict[str, tuple[list[int], list[int], list[bytes]]] = {
        t: ([], [], []) for n, t in wanted.items() if not is_frames(n)}
    depth_t: list[int] = []
    depth_seq: list[int] = []
    depth_name = next((n for n in wanted if is_frames(n)), None)
    depth_topic = wanted.get(depth_name) if depth_name else None
    depth_type = present[depth_topic][0] if depth_topic else ""
    depth_frames = Downsampler(depth_size)

    def on_small(topic: str):
        seqs, logs, datas = raw[topic]

        def add(seq: int, log_time: int, data: memoryview) -> None:
            seqs.append(seq)
            logs.append(log_time)
            datas.append(bytes(data))  # a copy: the scan reuses the buffer behind the view

        return add

    def on_depth(seq: int, log_time: int, data: memoryview) -> None:
        try:
            msg = parse_depth_cdr(depth_type, data)
            mm = to_mm(depth_type, msg)
        except (DepthFormatError, ValueError, struct.error) as err:
            raise IngestError(path, f"topic {depth_topic} ({depth_name}): {err}") from None
        depth_t.append(msg.stamp_ns if time_source == "header" else log_time)
        depth_seq.append(seq)
        depth_frames.add(mm)

    callbacks = {topic: on_small(topic) for topic in raw}
    if depth_topic:
        callbacks[depth_topic] = on_depth
    try:
        result = scan(path, callbacks)
    except NotMcapError as err:
        raise IngestError(path, str(err)) from None
    streams: dict[str, Stream] = {}
    for name, topic in wanted.items():
        msg_type = present[topic][0]
        if name == depth_name:
            streams[name] = _finish(name, topic, msg_type, np.asarray(depth_t, np.int64),
                                    depth_frames.frames(), np.asarray(depth_seq, np.int64))
            continue
        seqs, logs, datas = raw[topic]
        try:
            stamps, vals = cdr.decode_fixed(msg_type, datas)
        except cdr.CdrLayoutError as err:
            raise IngestError(path, f"topic {topic} ({name}, {msg_type}): {err}") from None
        log_t, seq = np.array(logs, np.int64), np.array(seqs, np.int64)
        t = stamps if (stamps is not None and time_source == "header") else log_t
        streams[name] = _finish(name, topic, msg_type, t, vals[:, columns(name)[msg_type]], seq)
    return SessionStreams(path, streams, result.metadata, result.damage)


def pose_xyyaw(stream: Stream) -> np.ndarray:
    """``(n, 3)`` x, y, yaw of a pose stream (yaw from the full quaternion)."""
    return xyyaw(stream.values)


def xyyaw(values: np.ndarray) -> np.ndarray:
    """``(n, 3)`` x, y, yaw of decoded pose columns ``(n, 6)`` x, y, qx, qy, qz, qw."""
    return np.column_stack([values[:, 0], values[:, 1], quaternion_to_yaw(values[:, 2:6])])
