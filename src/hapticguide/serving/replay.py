"""``hapticguide predict``: replay a recording through the :class:`Predictor`.

The recording is synchronized by the sync stage's own :func:`hapticguide.data.ingest.sync.sync_file`
(same topic map, resampling and bad-input handling as training data; a file that sync would
skip is refused with its reason), then its ticks are pushed one by one into the predictor. At
every tick with a full history and ``pred_steps`` recorded ticks ahead, the predictor is
asked for the next 3 s, with the recorded robot motion standing in for the robot's plan.

Outputs (formats in ``data/README.md``):

* an MCAP with every record of the input copied unchanged, plus, per prediction,
  ``nav_msgs/Path`` messages that Foxglove's 3D panel draws without plugins:
  ``/hapticguide/prediction`` (world frame), ``/hapticguide/prediction_robot`` (robot
  frame), ``/hapticguide/actual`` (the recorded future), ``/hapticguide/observed`` (the
  observed ticks), and ``/hapticguide/tf`` (``tf2_msgs/TFMessage``, world -> robot at every
  tick, so the robot-frame path lines up), with a Gaussian-head model
  ``/hapticguide/prediction_uncertainty`` (``visualization_msgs/MarkerArray``: per
  predicted tick the 90 % ellipse of the predicted position as a closed line strip in the
  world frame, as the model predicts it), and a metadata record ``hapticguide_predict``
  with the replay summary;
* a PNG (whole session, every few predictions, error per horizon) and an MP4 (one frame per
  tick) for people without Foxglove.

The summary accounts for every tick: predicted, waiting for history, stream breaks by
reason (:attr:`Predictor.breaks`, :attr:`Predictor.rejected`), and no recorded
future at the end of a segment.
"""

from __future__ import annotations

import functools
import json
import struct
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from hapticguide import registry
from hapticguide.config import IngestParams
from hapticguide.data.ros2msgs import schema_text, stamp
from hapticguide.evaluation.metrics import summarize
from hapticguide.evaluation.uncertainty import ellipse_outline
from hapticguide.geometry import yaw_to_quaternion
from hapticguide.io import atomic_path, list_column
from hapticguide.serving.predictor import Prediction, Predictor, RobotPlan
from hapticguide.serving.ticks import Tick

WORLD_FRAME = "world"
ROBOT_FRAME = "hapticguide_robot"
TOPICS = {  # topic -> ROS 2 type
    "/hapticguide/prediction": "nav_msgs/msg/Path",
    "/hapticguide/prediction_robot": "nav_msgs/msg/Path",
    "/hapticguide/actual": "nav_msgs/msg/Path",
    "/hapticguide/observed": "nav_msgs/msg/Path",
    "/hapticguide/tf": "tf2_msgs/msg/TFMessage",
}
UNCERTAINTY_TOPIC = "/hapticguide/prediction_uncertainty"  #: Gaussian-head models only
UNCERTAINTY_TYPE = "visualization_msgs/msg/MarkerArray"
ELLIPSE_LEVEL = 0.9  #: the region drawn (MCAP and PNG)
LINE_STRIP = 4  #: visualization_msgs/Marker type
CDR_LE = b"\x00\x01\x00\x00"  #: encapsulation header: plain CDR, little-endian


class ReplayError(ValueError):
    """A recording that cannot be replayed through this model; names the file."""


def synced_ticks(path: Path, ingest: IngestParams) -> tuple[dict, Any]:
    """Sync ``path`` with the sync stage's code; returns its report entry and table."""
    from hapticguide.data.ingest.sync import sync_file

    with tempfile.TemporaryDirectory(prefix="hapticguide-predict-") as tmp:
        p = ingest.model_copy(update={"out_dir": tmp})
        entry = sync_file(path, path.parent, p)
        if entry["status"] == "skipped":
            raise ReplayError(f"{path}: cannot be synchronized: {entry['reason']}")
        return entry, pq.read_table(entry["output"])


def ticks_of(table: Any) -> list[Tick]:
    """One :class:`Tick` per row of a synced table: each vector modality of
    :mod:`hapticguide.registry` (haptic) from its feature columns, the frame modality's
    image (depth) from its column; null -> ``None``."""
    col = {c: table[c].to_numpy() for c in ("t_ns", "robot_x", "robot_y", "robot_yaw",
                                             "human_x", "human_y", "human_yaw", "v_l", "v_r")}
    vectors = {m.letter: list_column_2d(table, m.features)
               for m in registry.vector_modalities()}
    frames, f_ok = None, np.zeros(table.num_rows, bool)
    if (m := registry.frame_modality()) is not None:
        meta = table.schema.metadata
        shape = (int(meta[b"depth_height"]), int(meta[b"depth_width"]))
        frames, f_ok = list_column(table, m.key, shape, fill=0)
    robot = np.stack([col["robot_x"], col["robot_y"], col["robot_yaw"]], -1)
    human = np.stack([col["human_x"], col["human_y"], col["human_yaw"]], -1)
    wheels = np.stack([col["v_l"], col["v_r"]], -1)
    return [Tick(int(col["t_ns"][i]), robot[i], human[i], wheels[i],
                 {k: v[i] if ok[i] else None for k, (v, ok) in vectors.items()},
                 frames[i] if f_ok[i] else None)
            for i in range(table.num_rows)]


def list_column_2d(table: Any, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Nullable float columns ``names`` as ``(n, len(names))`` and the rows where all exist."""
    ok = np.ones(table.num_rows, bool)
    for c in names:
        ok &= table[c].is_valid().to_numpy(zero_copy_only=False)
    return np.stack([table[c].fill_null(np.nan).to_numpy() for c in names], -1), ok


def push(predictor: Predictor, tick: Tick) -> str | None:
    """Push ``tick``; ``None`` when the predictor is ready, else why not (``rejected``,
    ``filling_history``)."""
    rejected_before = sum(predictor.rejected.values())
    if predictor.push(tick):
        return None
    rejected = sum(predictor.rejected.values()) > rejected_before
    return "rejected" if rejected else "filling_history"


def replay_tick(predictor: Predictor, ticks: list[Tick], i: int) -> tuple[str, dict | None]:
    """Push ``ticks[i]`` (``ticks[i + 1:]``: the recorded ticks after it); returns the tick's
    outcome (``predicted``, ``filling_history``, ``rejected``, ``no_recorded_future``) and,
    when predicted, its record (without ``index``).

    A prediction at tick ``i`` needs the ``pred`` recorded ticks after it, one period apart
    (the robot's plan and the truth); at the end of a segment there are none.
    """
    pred, tick_ns, tick = predictor.pred, predictor.tick_ns, ticks[i]
    not_ready = push(predictor, tick)
    if not_ready:
        return not_ready, None
    future = ticks[i + 1: i + 1 + pred]
    ahead = np.array([k.t_ns - tick.t_ns for k in future], np.int64)
    if ahead.size < pred or not np.array_equal(ahead, tick_ns * np.arange(1, pred + 1)):
        return "no_recorded_future", None
    plan = RobotPlan(np.stack([k.robot for k in future]), np.stack([k.wheels for k in future]))
    observed = ticks[i - predictor.obs + 1: i + 1]
    return "predicted", {"prediction": predictor.predict(plan),
                         "true": np.stack([k.human for k in future]),
                         "observed": np.stack([k.human for k in observed])}


def accounting(outcomes: Counter, predictor: Predictor) -> dict[str, Any]:
    """How every tick was used (:func:`replay_tick`'s outcomes and the predictor's counts)."""
    return {"ticks": sum(outcomes.values()), "predicted": outcomes["predicted"],
            "no_recorded_future": outcomes["no_recorded_future"],
            "rejected": dict(predictor.rejected),
            "filling_history": outcomes["filling_history"],
            "stream_breaks": dict(predictor.breaks)}


def replay(predictor: Predictor, ticks: list[Tick]) -> tuple[list[dict], dict[str, Any]]:
    """Push ``ticks`` in order; returns one record per prediction and the tick accounting."""
    records, outcomes = [], Counter()
    for i in range(len(ticks)):
        outcome, record = replay_tick(predictor, ticks, i)
        outcomes[outcome] += 1
        if record is not None:
            records.append({"index": i, **record})
    return records, accounting(outcomes, predictor)


# --- output MCAP ---------------------------------------------------------------------------


def _quaternion(yaw: float) -> dict:
    return dict(zip("xyzw", yaw_to_quaternion(yaw).tolist(), strict=True))


@functools.cache
def _path_layout(poses: int, name_bytes: int) -> struct.Struct:
    """The little-endian CDR layout of a ``nav_msgs/Path`` of ``poses`` poses whose frame
    ids take ``name_bytes`` (NUL included): each field at its alignment from the start of
    the payload, padding explicit."""
    fmt, at = ["<"], 0

    def field(code: str, size: int, align: int) -> None:
        nonlocal at
        pad = -at % align
        fmt.append(f"{pad}x{code}")
        at += pad + size

    header = (("i", 4, 4), ("I", 4, 4), ("I", 4, 4), (f"{name_bytes}s", name_bytes, 1))
    for f in (*header, ("I", 4, 4)):  # the path's header and the number of poses
        field(*f)
    for _ in range(poses):  # PoseStamped: header, position x y z, orientation x y z w
        for f in (*header, ("7d", 56, 8)):
            field(*f)
    return struct.Struct("".join(fmt))


def path_cdr(t_ns: int, frame: str, stamps: np.ndarray, poses: np.ndarray) -> bytes:
    """``nav_msgs/Path`` in CDR: poses ``(n, 3)`` x, y, yaw (z 0) with their own stamps.

    The bytes ROS 2's encoder (``mcap_ros2``'s) writes for the message, in one
    ``struct.pack`` instead of a walk over a dict per pose: 0.05 ms instead of about
    1 ms for the paths of a tick, which ``serve`` publishes between a tick's last sample
    and its prediction (``tests/test_serve_dds.py`` holds the two encoders equal)."""
    name = frame.encode() + b"\0"
    secs, nsecs = np.divmod(np.asarray(stamps, np.int64), 1_000_000_000)
    head = stamp(t_ns)
    values: list = [head["sec"], head["nanosec"], len(name), name, len(poses)]
    for sec, nsec, (x, y), q in zip(secs.tolist(), nsecs.tolist(), poses[:, :2].tolist(),
                                    yaw_to_quaternion(poses[:, 2]).tolist(), strict=True):
        values += [sec, nsec, len(name), name, x, y, 0.0, *q]
    return CDR_LE + _path_layout(len(poses), len(name)).pack(*values)


def tf_msg(t_ns: int, robot: np.ndarray) -> dict:
    """``tf2_msgs/TFMessage`` with the robot's pose as world -> :data:`ROBOT_FRAME`."""
    return {"transforms": [{
        "header": {"stamp": stamp(t_ns), "frame_id": WORLD_FRAME},
        "child_frame_id": ROBOT_FRAME,
        "transform": {"translation": {"x": float(robot[0]), "y": float(robot[1]), "z": 0.0},
                      "rotation": _quaternion(robot[2])}}]}


def uncertainty_msg(p: Prediction, tick_ns: int) -> dict:
    """``visualization_msgs/MarkerArray``: one closed line strip per predicted tick, the
    :data:`ELLIPSE_LEVEL` ellipse of ``p.cov`` around ``p.world`` (world frame, z = 0),
    fading with the horizon and living one tick (the next prediction replaces it)."""
    rings = ellipse_outline(p.world[:, :2], p.cov, ELLIPSE_LEVEL)
    steps = len(rings)
    return {"markers": [{
        "header": {"stamp": stamp(int(t)), "frame_id": WORLD_FRAME},
        "ns": "hapticguide_uncertainty", "id": k, "type": LINE_STRIP, "action": 0,
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "scale": {"x": 0.01, "y": 0.0, "z": 0.0},
        "color": {"r": 0.12, "g": 0.47, "b": 0.71, "a": 1.0 - 0.6 * k / max(steps - 1, 1)},
        "lifetime": stamp(tick_ns), "frame_locked": False,
        "points": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in ring],
        "colors": [], "text": "", "mesh_resource": "", "mesh_use_embedded_materials": False}
        for k, (t, ring) in enumerate(zip(p.future_t_ns, rings, strict=True))]}


def replay_messages(ticks: list[Tick], records: list[dict],
                    tick_ns: int) -> Iterator[tuple[str, int, bytes]]:
    """``(topic, log time, CDR bytes)`` of everything the replay adds, in time order."""
    by_index = {r["index"]: r for r in records}
    tf, markers = _encoder(TOPICS["/hapticguide/tf"]), _encoder(UNCERTAINTY_TYPE)
    for i, tick in enumerate(ticks):
        yield "/hapticguide/tf", tick.t_ns, tf(tf_msg(tick.t_ns, tick.robot))
        rec = by_index.get(i)
        if rec is None:
            continue
        p: Prediction = rec["prediction"]
        obs_t = tick.t_ns - tick_ns * np.arange(len(rec["observed"]) - 1, -1, -1)
        yield "/hapticguide/prediction", p.t_ns, path_cdr(p.t_ns, WORLD_FRAME, p.future_t_ns,
                                                           p.world)
        yield "/hapticguide/prediction_robot", p.t_ns, path_cdr(
            p.t_ns, ROBOT_FRAME, p.future_t_ns, p.robot_frame)
        if rec["true"] is not None:  # live, with a planned future: not recorded yet
            yield "/hapticguide/actual", p.t_ns, path_cdr(p.t_ns, WORLD_FRAME,
                                                           p.future_t_ns, rec["true"])
        yield "/hapticguide/observed", p.t_ns, path_cdr(p.t_ns, WORLD_FRAME, obs_t,
                                                         rec["observed"])
        if p.cov is not None:
            yield UNCERTAINTY_TOPIC, p.t_ns, markers(uncertainty_msg(p, tick_ns))


def copy_records(src: Path, writer: Writer) -> str | None:
    """Copy every schema, channel, message, attachment and metadata record of ``src``.

    Returns ``None``, or what stopped the copy early on a damaged file (the messages
    before that point are kept; the summary reports it).
    """
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    with src.open("rb") as fh:
        try:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, Schema | Channel) and rec.id in (
                        schema_ids if isinstance(rec, Schema) else channel_ids):
                    continue  # repeated in the summary section
                if isinstance(rec, Schema):
                    schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    channel_ids[rec.id] = writer.register_channel(
                        rec.topic, rec.message_encoding, schema_ids[rec.schema_id],
                        dict(rec.metadata))
                elif isinstance(rec, Message):
                    writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data,
                                       rec.publish_time, rec.sequence)
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Attachment):
                    writer.add_attachment(rec.create_time, rec.log_time, rec.name,
                                          rec.media_type, rec.data)
        except Exception as err:  # truncated or corrupt input: keep what was complete
            return f"input copied up to byte {fh.tell()}: {type(err).__name__}: {err}"
    return None


@functools.cache
def _encoder(ros_type: str) -> Callable[[dict], bytes]:
    """The CDR encoder of ``ros_type``'s messages given as dicts (built once)."""
    from mcap_ros2._dynamic import serialize_dynamic  # the encoder mcap_ros2's Writer uses

    return serialize_dynamic(ros_type, schema_text(ros_type))[ros_type]


def topic_encoders(topics: dict[str, str]) -> dict[str, Callable[[dict], bytes]]:
    """Per topic (topic -> ROS 2 type), the CDR encoder of its messages given as dicts."""
    return {topic: _encoder(t) for topic, t in topics.items()}


def register_topics(writer: Writer, topics: dict[str, str]) -> dict[str, int]:
    """Register ``topics`` (topic -> ROS 2 type) on ``writer``: their channel ids."""
    schemas: dict[str, int] = {}
    channels = {}
    for topic, ros_type in topics.items():
        if ros_type not in schemas:
            schemas[ros_type] = writer.register_schema(ros_type, "ros2msg",
                                                       schema_text(ros_type).encode())
        channels[topic] = writer.register_channel(topic, "cdr", schemas[ros_type])
    return channels


def output_topics(gaussian: bool) -> dict[str, str]:
    """The topics ``predict`` adds (topic -> ROS 2 type); the uncertainty with a head."""
    return {**TOPICS, UNCERTAINTY_TOPIC: UNCERTAINTY_TYPE} if gaussian else dict(TOPICS)


def write_mcap(src: Path, out: Path, ticks: list[Tick], records: list[dict], tick_ns: int,
               summary: dict[str, Any], topics: dict[str, str]) -> str:
    """The output MCAP (module docstring), written atomically, with ``topics``
    (:func:`output_topics`).

    Returns ``"complete"`` or what stopped the copy of the input (:func:`copy_records`).
    """
    with atomic_path(out) as tmp, tmp.open("wb") as fh:
        writer = Writer(fh, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="hapticguide predict")
        copied = copy_records(src, writer) or "complete"
        channels = register_topics(writer, topics)
        counts: dict[str, int] = {}
        for topic, t_ns, data in replay_messages(ticks, records, tick_ns):
            writer.add_message(channels[topic], t_ns, data, t_ns, counts.get(topic, 0))
            counts[topic] = counts.get(topic, 0) + 1
        meta = {**summary, "input_copy": copied}
        writer.add_metadata("hapticguide_predict", {
            k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()})
        writer.finish()
    return copied


def load_predictor(model: Path | str, vae: Path | str | None,
                   ingest: IngestParams) -> Predictor:
    """The :class:`Predictor` of ``model``; refused if it was trained on another tick rate."""
    predictor = Predictor.load(model, vae)
    if abs(predictor.tick_hz - ingest.tick_hz) > 1e-9:
        raise ReplayError(f"model {model} was trained on {predictor.tick_hz} Hz ticks; "
                          f"ingest.tick_hz is {ingest.tick_hz}")
    return predictor


def run_predict(recording: Path, model: Path | str, out: Path, ingest: IngestParams, *,
                vae: Path | str | None = None, png: Path | None = None,
                video: Path | None = None, uncertainty: bool = False) -> dict[str, Any]:
    """Replay ``recording`` through the model; write ``out`` (MCAP), ``png``, ``video``.

    Returns the summary (also stored in the MCAP's ``hapticguide_predict`` metadata).
    Refused with :class:`ReplayError` before anything is written when the recording cannot
    be synchronized, lacks a modality the model reads, uses another tick rate, or when
    ``uncertainty`` requires the predicted Gaussians of a model without the Gaussian head.
    """
    from hapticguide.serving.replay_plots import plot_replay, write_video

    predictor = load_predictor(model, vae, ingest)
    if uncertainty and not predictor.gaussian:
        raise ReplayError(f"{model}: a point model (no Gaussian head), so no uncertainty to "
                          "write; use a Gaussian-head checkpoint (models/gru/<protocol>/"
                          "gauss_<variant>/...)")
    entry, table = synced_ticks(recording, ingest)
    topics = ingest.topics.model_dump()
    for m in registry.modalities():
        if m.letter in predictor.groups and not entry["modalities"][m.key]:
            raise ReplayError(f"{recording}: model {predictor.config.modality} reads "
                              f"{m.key}, but the recording has no {m.key} stream (topic map: "
                              f"{topics.get(m.key)})")
    ticks = ticks_of(table)
    records, accounting = replay(predictor, ticks)
    metrics = (summarize(np.stack([r["prediction"].world for r in records]),
                         np.stack([r["true"] for r in records])) if records else {})
    summary = {"recording": str(recording), "model": str(model), "sync_status": entry["status"],
               "sync_reason": entry.get("reason", ""), **accounting, "metrics": metrics}
    summary["input_copy"] = write_mcap(recording, out, ticks, records, predictor.tick_ns,
                                       summary, output_topics(predictor.gaussian))
    title = f"{entry.get('participant', '?')}/{entry.get('session', '?')}"
    if png is not None:
        plot_replay(ticks, records, 1 / ingest.tick_hz, png, title, ELLIPSE_LEVEL)
    if video is not None:
        write_video(ticks, records, ingest.tick_hz, video)
    return summary
