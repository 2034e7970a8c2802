"""Small, hand-controlled ROS 2 MCAP sessions for the sync tests.

A session is built as a list of :class:`Entry` (one message each, in file order) from
smooth analytic trajectories, so a test can perturb it (swap, duplicate, NaN, clock jump)
before :func:`write_mcap` writes it, and can check the synced table against the analytic
truth (:func:`robot_truth`, :func:`human_truth`, :func:`cmd_truth`).

Messages are CDR-encoded with ``mcap_ros2``'s own encoder and written with the plain
``mcap`` writer, which also allows channels that carry no message at all.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mcap.well_known import SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_ros2._dynamic import serialize_dynamic

from hapticguide.data.ros2msgs import schema_text
from hapticguide.geometry import wrap_angle, yaw_to_quaternion

T0_NS = 1_700_000_000_000_000_000  # a multiple of the 250 ms tick
TOPICS = {
    "robot_pose": "/vicon/robot/pose",
    "human_pose": "/vicon/human/pose",
    "robot_cmd": "/cmd_vel",
    "haptic": "/haptic/position",
    "depth": "/camera/depth/image_raw",
}
_SEP = "=" * 80
COMPRESSED_IMAGE_TEXT = (
    "std_msgs/Header header\nstring format\nuint8[] data\n"
    f"{_SEP}\nMSG: std_msgs/Header\n{schema_text('std_msgs/msg/Header')}"
)
TYPES = {
    "robot_pose": "geometry_msgs/msg/PoseStamped",
    "human_pose": "geometry_msgs/msg/PoseStamped",
    "robot_cmd": "geometry_msgs/msg/Twist",
    "haptic": "geometry_msgs/msg/PointStamped",
}
DEPTH_TYPES = {"16UC1": "sensor_msgs/msg/Image", "32FC1": "sensor_msgs/msg/Image",
               "rgb8": "sensor_msgs/msg/Image",  # a colour image: not depth, must be refused
               "png16": "sensor_msgs/msg/CompressedImage",
               "png32": "sensor_msgs/msg/CompressedImage"}
DEPTH_SHAPE = (96, 128)  # raw frame height, width (2x the 48 x 64 VAE input)


# --- analytic truth (t: seconds since T0) -----------------------------------------------
def robot_truth(t: np.ndarray) -> np.ndarray:
    """Robot (x, y, yaw); the yaw sweeps through +-pi during the first seconds."""
    t = np.asarray(t, float)
    return np.stack([1.0 + 0.3 * t, 2.0 + 0.2 * np.sin(0.5 * t),
                     wrap_angle(2.8 + 0.4 * t)], axis=-1)


def human_truth(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, float)
    r = robot_truth(t)
    return np.stack([r[:, 0] - 0.8, r[:, 1] + 0.1 * np.cos(t), wrap_angle(r[:, 2] + 0.1)],
                    axis=-1)


def cmd_truth(t: np.ndarray) -> np.ndarray:
    """(v, omega) of the command published at ``t``."""
    t = np.asarray(t, float)
    return np.stack([0.3 + 0.05 * np.sin(t), 0.4 + 0.1 * np.cos(t)], axis=-1)


def haptic_truth(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, float)
    return np.stack([0.02 * np.sin(t), 0.01 * np.cos(t)], axis=-1)


def depth_frame_mm(k: int) -> np.ndarray:
    """Raw frame ``k`` in mm (uint16, 0 invalid), constant over 2x2 blocks.

    Because every 2x2 block is constant, the valid-only 2x downsampling of it is exactly
    ``frame[::2, ::2]``; the top-left block carries ``1000 + k`` to identify the frame.
    """
    h, w = DEPTH_SHAPE
    yy, xx = np.mgrid[0 : h // 2, 0 : w // 2]
    small = (800 + 37 * yy + 11 * xx).astype(np.uint16)
    small[:, : w // 8] = 0  # a band of invalid pixels (no return)
    small[10:14, 40:50] = 0
    small[0, 0] = 1000 + k
    return np.repeat(np.repeat(small, 2, axis=0), 2, axis=1)


# --- sessions ----------------------------------------------------------------------------
@dataclass
class Entry:
    """One message: logical stream, header stamp, log time and payload values."""

    stream: str
    stamp_ns: int
    log_ns: int
    values: tuple | np.ndarray
    frame: int = -1  # depth frame number


@dataclass
class Session:
    entries: list[Entry]
    depth_encoding: str | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    empty_topics: tuple[str, ...] = ()  # streams with a channel but no message

    def of(self, stream: str) -> list[Entry]:
        return [e for e in self.entries if e.stream == stream]


def _times(hz: float, duration_s: float, phase_s: float) -> np.ndarray:
    return np.arange(phase_s, duration_s, 1.0 / hz)


def build_session(duration_s: float = 12.0, *, pose_hz: float = 100.0, cmd_hz: float = 10.0,
                  haptic_hz: float | None = 100.0, depth: str | None = None,
                  depth_hz: float = 4.0, participant: str = "px", session: str = "s1",
                  source: str = "sim") -> Session:
    """A clean session; entries in file order (acquisition time + a small latency)."""
    items: list[tuple[float, Entry]] = []

    def add(stream: str, ts: np.ndarray, vals: np.ndarray | None, latency_s: float) -> None:
        for i, t in enumerate(ts):
            stamp = T0_NS + round(t * 1e9)
            log = stamp + round(latency_s * 1e9)
            v = tuple(vals[i]) if vals is not None else ()
            items.append((t + latency_s, Entry(stream, stamp, log, v, frame=i)))

    t = _times(pose_hz, duration_s, 0.003)
    add("robot_pose", t, robot_truth(t), 0.002)
    t = _times(pose_hz, duration_s, 0.0045)
    add("human_pose", t, human_truth(t), 0.0021)
    t = _times(cmd_hz, duration_s, 0.017)
    add("robot_cmd", t, cmd_truth(t), 0.001)
    if haptic_hz:
        t = _times(haptic_hz, duration_s, 0.001)
        add("haptic", t, haptic_truth(t), 0.0005)
    if depth:
        t = _times(depth_hz, duration_s, 0.010)
        add("depth", t, None, 0.030)
    items.sort(key=lambda it: it[0])
    meta = {"session": {"participant": participant, "session": session, "source": source}}
    return Session([e for _, e in items], depth, meta)


# --- encoding ----------------------------------------------------------------------------
def _stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def _depth_msg(encoding: str, mm: np.ndarray, header: dict) -> dict:
    h, w = mm.shape
    if encoding == "16UC1":
        return {"header": header, "height": h, "width": w, "encoding": "16UC1",
                "is_bigendian": 0, "step": w * 2, "data": mm.astype("<u2").tobytes()}
    if encoding == "32FC1":
        m = np.where(mm > 0, mm.astype(np.float32) / np.float32(1000), np.nan)
        return {"header": header, "height": h, "width": w, "encoding": "32FC1",
                "is_bigendian": 0, "step": w * 4, "data": m.astype("<f4").tobytes()}
    if encoding == "rgb8":
        return {"header": header, "height": h, "width": w, "encoding": "rgb8",
                "is_bigendian": 0, "step": w * 3, "data": bytes(h * w * 3)}
    if encoding == "png16":
        ok, png = cv2.imencode(".png", mm.astype(np.uint16))
        assert ok
        data = struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()
        return {"header": header, "format": "16UC1; compressedDepth png", "data": data}
    if encoding == "png32":  # image_transport's inverse-depth quantisation
        quant_a = 100.0 * 101.0
        quant_b = 1.0 - quant_a / 10.0
        d = mm.astype(np.float64) / 1000
        inv = np.where(d > 0, quant_a / np.where(d > 0, d, 1) + quant_b, 0)
        ok, png = cv2.imencode(".png", np.rint(inv).astype(np.uint16))
        assert ok
        data = struct.pack("<iff", 0, quant_a, quant_b) + png.tobytes()
        return {"header": header, "format": "32FC1; compressedDepth png", "data": data}
    raise ValueError(encoding)


def _message(stream: str, e: Entry, encoding: str | None) -> dict:
    header = {"stamp": _stamp(e.stamp_ns), "frame_id": "world"}
    v = e.values
    if stream in ("robot_pose", "human_pose"):
        q = yaw_to_quaternion(np.asarray(v[2], float))
        return {"header": header, "pose": {
            "position": {"x": float(v[0]), "y": float(v[1]), "z": 1.0},
            "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]),
                            "w": float(q[3])}}}
    if stream == "robot_cmd":
        return {"linear": {"x": float(v[0]), "y": 0.0, "z": 0.0},
                "angular": {"x": 0.0, "y": 0.0, "z": float(v[1])}}
    if stream == "haptic":
        return {"header": header, "point": {"x": float(v[0]), "y": float(v[1]), "z": 0.0}}
    if stream == "depth":
        return _depth_msg(encoding or "16UC1", depth_frame_mm(e.frame), header)
    raise ValueError(stream)


def write_mcap(path: Path, session: Session, chunk_size: int = 256 * 1024) -> Path:
    """Write ``session`` in its entry order (zstd chunks with CRCs)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    streams = list(dict.fromkeys([*(e.stream for e in session.entries),
                                  *session.empty_topics]))
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="hapticguide-tests")
        channels, encoders = {}, {}
        for s in streams:
            ty = DEPTH_TYPES[session.depth_encoding or "16UC1"] if s == "depth" else TYPES[s]
            text = COMPRESSED_IMAGE_TEXT if ty.endswith("CompressedImage") else schema_text(ty)
            sid = w.register_schema(ty, SchemaEncoding.ROS2, text.encode())
            channels[s] = w.register_channel(TOPICS[s], "cdr", sid)
            encoders[s] = serialize_dynamic(ty, text)[ty]
        for name, data in session.metadata.items():
            w.add_metadata(name, data)
        for i, e in enumerate(session.entries):
            data = encoders[e.stream](_message(e.stream, e, session.depth_encoding))
            w.add_message(channels[e.stream], log_time=e.log_ns, data=data,
                          publish_time=e.log_ns, sequence=i)
        w.finish()
    return path
