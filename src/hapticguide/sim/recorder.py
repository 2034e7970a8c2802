"""Turn one session's physics truth into the MCAP log a real robot would record.

Each sensor samples the truth at its own native rate and clock phase; header stamps carry
the acquisition time (with a little jitter) and log times add a per-stream transport
latency, as rosbag2 records them. The depth camera is either triggered at every tick of the
robot's 4 Hz clock (``sensors.depth_camera: triggered``, the paper's synchronized
acquisition: stamped mid-exposure, just before the tick) or free-running with a random
phase and stamp jitter (``free``). Motion capture loses markers during occlusions (no
message, like a Vicon bridge), the depth camera occasionally drops a frame. Messages are
written in log-time order into zstd chunks with CRCs.

Topics (ROS 2, ``cdr``):

===========================  ==============================  ===============================
topic                        type                            content
===========================  ==============================  ===============================
``/vicon/robot/pose``        ``geometry_msgs/msg/PoseStamped``  robot centre, world, ~100 Hz
``/vicon/human/pose``        ``geometry_msgs/msg/PoseStamped``  torso marker, world, ~100 Hz
``/cmd_vel``                 ``geometry_msgs/msg/Twist``        follower command, ~10 Hz
``/haptic/position``         ``geometry_msgs/msg/PointStamped`` end effector rel. device origin
``/haptic/force``            ``geometry_msgs/msg/WrenchStamped`` force rendered on the hand
``/camera/depth/image_raw``  ``sensor_msgs/msg/Image``          640x480 16UC1 mm, ~4 fps
===========================  ==============================  ===============================

Metadata record ``session``: ``participant``, ``session``, ``source`` (``sim``), ``seed``;
record ``participant_traits``: the drawn traits (ground truth, for analysis only).
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap_ros2.writer import Writer

from hapticguide.config import SimParams
from hapticguide.data.ros2msgs import schema_text, stamp
from hapticguide.geometry import wrap_angle
from hapticguide.io import atomic_path
from hapticguide.sim.depth import (
    BodyShape,
    BodyState,
    CameraModel,
    CameraOutsideRoomError,
    DepthCamera,
)
from hapticguide.sim.participants import Participant
from hapticguide.sim.physics import Truth

TOPICS = {
    "robot_pose": ("/vicon/robot/pose", "geometry_msgs/msg/PoseStamped"),
    "human_pose": ("/vicon/human/pose", "geometry_msgs/msg/PoseStamped"),
    "cmd": ("/cmd_vel", "geometry_msgs/msg/Twist"),
    "haptic": ("/haptic/position", "geometry_msgs/msg/PointStamped"),
    "force": ("/haptic/force", "geometry_msgs/msg/WrenchStamped"),
    "depth": ("/camera/depth/image_raw", "sensor_msgs/msg/Image"),
}
ROBOT_MARKER_Z_M = 0.40
TORSO_MARKER_Z_M = 1.25


@dataclass
class Stream:
    """One sensor's samples: acquisition times (s since session start) and log latency."""

    t: np.ndarray
    log_delay: np.ndarray


def _grid(rng: np.random.Generator, hz: float, duration: float, jitter_s: float) -> np.ndarray:
    """Native sample instants: a free-running clock with a random phase plus stamp jitter."""
    t = np.arange(rng.uniform(0, 1 / hz), duration, 1 / hz)
    return np.clip(t + rng.normal(0, jitter_s, t.size), 0, duration)


def _triggered(hz: float, duration: float, exposure_s: float, t0_ns: int) -> np.ndarray:
    """Frames of a camera triggered at every absolute multiple of its period (the robot's
    tick clock), stamped mid-exposure: half an exposure before the trigger completes, so a
    tick's frame is stamped at or just before the tick (never after it)."""
    period_ns = round(1e9 / hz)
    first = -(-t0_ns // period_ns) * period_ns - t0_ns  # first trigger, ns after the start
    triggers = np.arange(first, round(duration * 1e9) + 1, period_ns) / 1e9
    return np.clip(triggers - exposure_s / 2, 0, duration)


def _occlude(rng: np.random.Generator, t: np.ndarray, rate_hz: float, dur: tuple) -> np.ndarray:
    """Mask of samples that survive random occlusion intervals."""
    keep = np.ones(t.size, bool)
    for _ in range(rng.poisson(rate_hz * (t[-1] if t.size else 0))):
        start = rng.uniform(0, t[-1])
        keep &= ~((t >= start) & (t < start + rng.uniform(*dur)))
    return keep


def _latency(rng: np.random.Generator, n: int, ms: tuple[float, float]) -> np.ndarray:
    return rng.uniform(ms[0], ms[1], n) / 1000


def _interp_pose(t: np.ndarray, poses: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Poses at instants ``at``: position linear, yaw on the unwrapped angle."""
    yaw = np.unwrap(poses[:, 2])
    return np.stack(
        [np.interp(at, t, poses[:, 0]), np.interp(at, t, poses[:, 1]),
         wrap_angle(np.interp(at, t, yaw))], axis=-1)


def _quat(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) of yaw about z then pitch about the body y axis."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    return np.stack([-sy * sp, cy * sp, sy * cp, cy * cp], axis=-1)


class SessionRecorder:
    """Samples the sensors of one session and writes its MCAP file."""

    def __init__(self, params: SimParams, person: Participant, truth: Truth,
                 rng: np.random.Generator, t0_ns: int):
        self.p, self.person, self.truth, self.rng, self.t0_ns = params, person, truth, rng, t0_ns
        s = params.sensors
        dur = float(truth.t[-1])
        jit = s.stamp_jitter_ms / 1000
        self.streams: dict[str, Stream] = {}
        for key, hz, lat in (("robot_pose", s.mocap_hz, s.mocap_latency_ms),
                             ("human_pose", s.mocap_hz, s.mocap_latency_ms),
                             ("haptic", s.haptic_hz, s.haptic_latency_ms)):
            t = _grid(rng, hz, dur, jit)
            if key != "haptic":  # markers are occluded; the robot's less often (more markers)
                rate = s.occlusion_rate_hz * (0.3 if key == "robot_pose" else 1.0)
                t = t[_occlude(rng, t, rate, s.occlusion_duration_s)]
            self.streams[key] = Stream(t, _latency(rng, t.size, lat))
        self.streams["force"] = self.streams["haptic"]
        self.streams["cmd"] = Stream(truth.cmd_t, _latency(rng, truth.cmd_t.size, s.cmd_latency_ms))
        if s.depth_camera == "triggered":
            t = _triggered(s.depth_hz, dur, s.depth_exposure_ms / 1000, t0_ns)
        else:
            t = _grid(rng, s.depth_hz, dur, s.depth_jitter_ms / 1000)
        t = t[rng.random(t.size) >= s.depth_drop_probability]
        self.streams["depth"] = Stream(t, _latency(rng, t.size, s.depth_latency_ms))
        bs = person.body_scale
        self.shape = BodyShape(
            torso_half_width=0.18 * bs, torso_half_depth=0.11 * bs,
            torso_half_height=0.30 * bs, torso_center_height=1.25 * bs,
            head_radius=0.095 * bs, hip_half_width=0.17 * bs, hip_half_height=0.25 * bs,
        )
        self.camera = DepthCamera(CameraModel(), params.room_m)

    # --- message builders -----------------------------------------------------------------
    def _header(self, t: float, frame: str) -> dict[str, Any]:
        return {"stamp": stamp(self.t0_ns + round(t * 1e9)), "frame_id": frame}

    def _pose_msgs(self, key: str) -> Iterator[tuple[float, dict]]:
        st, tr, s = self.streams[key], self.truth, self.p.sensors
        src = tr.robot if key == "robot_pose" else tr.torso
        pose = _interp_pose(tr.t, src, st.t)
        n = st.t.size
        pos = pose[:, :2] + self.rng.normal(0, s.mocap_noise_m, (n, 2))
        yaw = pose[:, 2] + np.radians(self.rng.normal(0, s.mocap_yaw_noise_deg, n))
        if key == "human_pose":  # forward lean tilts the torso marker frame
            z = TORSO_MARKER_Z_M * self.person.body_scale
            pitch = np.arctan2(np.interp(st.t, tr.t, tr.lean), 0.5)
        else:
            z, pitch = ROBOT_MARKER_Z_M, np.zeros(n)
        q = _quat(yaw, pitch)
        for i in range(n):
            yield st.t[i] + st.log_delay[i], {
                "header": self._header(st.t[i], "world"),
                "pose": {"position": {"x": pos[i, 0], "y": pos[i, 1], "z": z},
                         "orientation": dict(zip("xyzw", q[i].tolist(), strict=True))},
            }

    def _haptic_msgs(self) -> Iterator[tuple[float, dict]]:
        st, tr = self.streams["haptic"], self.truth
        r = np.stack([np.interp(st.t, tr.t, tr.r[:, k]) for k in (0, 1)], axis=-1)
        r += self.rng.normal(0, self.p.sensors.haptic_noise_m, r.shape)
        for i in range(st.t.size):
            yield st.t[i] + st.log_delay[i], {
                "header": self._header(st.t[i], "haptic_base"),
                "point": {"x": r[i, 0], "y": r[i, 1], "z": 0.0},
            }

    def _force_msgs(self) -> Iterator[tuple[float, dict]]:
        st, tr = self.streams["force"], self.truth
        f = np.stack([np.interp(st.t, tr.t, tr.force[:, k]) for k in (0, 1)], axis=-1)
        zero = {"x": 0.0, "y": 0.0, "z": 0.0}
        for i in range(st.t.size):
            yield st.t[i] + st.log_delay[i], {
                "header": self._header(st.t[i], "haptic_base"),
                "wrench": {"force": {"x": f[i, 0], "y": f[i, 1], "z": 0.0}, "torque": zero},
            }

    def _cmd_msgs(self) -> Iterator[tuple[float, dict]]:
        st, cmd = self.streams["cmd"], self.truth.cmd
        for i in range(st.t.size):
            yield st.t[i] + st.log_delay[i], {
                "linear": {"x": cmd[i, 0], "y": 0.0, "z": 0.0},
                "angular": {"x": 0.0, "y": 0.0, "z": cmd[i, 1]},
            }

    def _depth_msgs(self) -> Iterator[tuple[float, dict]]:
        st, tr = self.streams["depth"], self.truth
        cam = self.camera.camera
        for i in range(st.t.size):
            k = int(np.clip(np.searchsorted(tr.t, st.t[i]), 0, tr.t.size - 1))
            body = BodyState(x=tr.torso[k, 0], y=tr.torso[k, 1], yaw=tr.torso[k, 2],
                             lean_m=tr.lean[k], shoulder=tuple(tr.shoulder[k]),
                             hand=tuple(tr.hand[k]),
                             feet=(tuple(tr.feet[k, 0]), tuple(tr.feet[k, 1])))
            try:
                img = self.camera.render(tuple(tr.robot[k]), body, self.shape, self.rng)
            except CameraOutsideRoomError as e:
                raise CameraOutsideRoomError(f"depth frame at t = {st.t[i]:.3f} s: {e}") from e
            yield st.t[i] + st.log_delay[i], {
                "header": self._header(st.t[i], "camera_depth_optical_frame"),
                "height": cam.height, "width": cam.width, "encoding": "16UC1",
                "is_bigendian": 0, "step": cam.width * 2, "data": img.tobytes(),
            }

    def write(self, path: Path, metadata: dict[str, dict[str, str]]) -> dict[str, int]:
        """Write the MCAP atomically (temp file, then rename); returns messages per topic.

        Raises :class:`~hapticguide.sim.depth.CameraOutsideRoomError` naming ``path`` and the
        frame's time when a depth frame would be rendered from outside the room (and
        writes nothing)."""
        counts: dict[str, int] = {}
        sources = {
            "robot_pose": self._pose_msgs("robot_pose"),
            "human_pose": self._pose_msgs("human_pose"),
            "cmd": self._cmd_msgs(),
            "haptic": self._haptic_msgs(),
            "force": self._force_msgs(),
            "depth": self._depth_msgs(),
        }
        merged = heapq.merge(*(_tagged(key, gen) for key, gen in sources.items()),
                             key=lambda e: e[0])
        with atomic_path(path) as tmp, tmp.open("wb") as fh:
            writer = Writer(fh)
            schemas = {k: writer.register_msgdef(ty, schema_text(ty)) for k, (_, ty) in
                       TOPICS.items()}
            for name, data in metadata.items():
                writer.add_metadata(name, data)
            try:
                for t, key, msg in merged:
                    log_ns = self.t0_ns + round(t * 1e9)
                    writer.write_message(TOPICS[key][0], schemas[key], msg, log_time=log_ns,
                                         publish_time=log_ns, sequence=counts.get(key, 0))
                    counts[key] = counts.get(key, 0) + 1
            except CameraOutsideRoomError as e:
                raise CameraOutsideRoomError(f"{path}: {e}") from e
            writer.finish()
        return counts


def _tagged(key: str, gen: Iterator[tuple[float, dict]]) -> Iterator[tuple[float, str, dict]]:
    for t, msg in gen:
        yield t, key, msg


def session_start_ns(params: SimParams, index: int) -> int:
    """Wall-clock start of the ``index``-th session: sessions are an hour apart."""
    return params.start_time_ns + index * 3_600_000_000_000
