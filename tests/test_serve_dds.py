"""``hapticguide serve`` and ``play`` over DDS on the loopback interface.

A tiny simulated session is played faster than real time into the node; what it publishes
must be what ``hapticguide predict`` writes for the same session and model. Every test
uses its own DDS domain (from the process id), so parallel runs do not hear each other.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from hapticguide.config import Params
from hapticguide.data.ros2msgs import schema_text, stamp
from hapticguide.geometry import wrap_angle, yaw_to_quaternion
from hapticguide.serving import dds
from hapticguide.serving.dds import Bus
from hapticguide.serving.play import run_play
from hapticguide.serving.replay import (
    TOPICS,
    load_predictor,
    path_cdr,
    run_predict,
    synced_ticks,
    ticks_of,
    topic_encoders,
)
from hapticguide.serving.robot_plan import hold_plan
from hapticguide.serving.serve import LiveServer, model_ingest, run_serve
from hapticguide.serving.ticks import Tick

# DDS on the loopback configuration only, whatever the shell sets (a robot's, say)
os.environ["CYCLONEDDS_URI"] = dds.LOOPBACK_CONFIG
DOMAIN = 100 + os.getpid() % 100
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
UNKNOWN_CHANNEL = "Unknown channel ID: "


def mcap_messages(path: Path, topics) -> dict[str, list[tuple[int, bytes]]]:
    """Topic -> ``(log time, CDR bytes)`` of ``topics`` in ``path``, in file order."""
    out: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
    with path.open("rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(topics=list(topics)):
            out[channel.topic].append((message.log_time, message.data))
    return out


def wait_for(condition, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


@pytest.fixture(scope="module")
def session(tiny_run) -> tuple[Params, Path]:
    params, results = tiny_run
    return params, Path(results[0].path)


def predict_offline(session, model: Path, out: Path, vae: Path | None = None
                    ) -> tuple[dict, dict]:
    """``hapticguide predict`` of the session: its summary and its messages per topic."""
    params, path = session
    summary = run_predict(path, model, out, params.ingest, vae=vae)
    assert summary["predicted"] > 5
    return summary, mcap_messages(out, TOPICS)


@pytest.fixture(scope="module")
def offline(session, tiny_rh_model: Path, tmp_path_factory) -> tuple[dict, dict]:
    return predict_offline(session, tiny_rh_model,
                           tmp_path_factory.mktemp("offline") / "offline.mcap")


class FoxgloveSubscriber(threading.Thread):
    """A Foxglove WebSocket client on 127.0.0.1 that, as the Foxglove app does, subscribes
    to every channel the server advertises, and keeps each message's payload per topic,
    until the server closes the connection. It offers the SDK's subprotocol
    ``foxglove.sdk.v1`` (the only one foxglove-sdk 0.30's server accepts) and its
    predecessor ``foxglove.websocket.v1``: the same advertise/subscribe and message frames."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                          proxy=None, max_size=None, open_timeout=10)
        assert self.ws.subprotocol in SUBPROTOCOLS
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.messages: dict[str, list[bytes]] = defaultdict(list)
        self._topic_of: dict[int, str] = {}  # subscription id -> topic
        self._sub_of: dict[int, int] = {}  # channel id -> subscription id

    def run(self) -> None:
        with self.ws:
            try:
                for frame in self.ws:
                    if isinstance(frame, str):
                        self._control(json.loads(frame))
                    elif frame[0] == 1:  # message data: opcode, subscription, time, payload
                        (sub,) = struct.unpack_from("<I", frame, 1)
                        self.messages[self._topic_of[sub]].append(frame[13:])
            except ConnectionClosed:
                pass

    def _control(self, msg: dict) -> None:
        """Subscribe to what is advertised; again to a channel the server said it did not
        know yet (foxglove-sdk 0.30 sometimes advertises a channel to a connected client
        before it accepts subscriptions to it: ``Unknown channel ID``)."""
        if msg["op"] == "advertise":
            subscriptions = []
            for channel in msg["channels"]:
                sub = len(self._topic_of) + 1
                self._topic_of[sub] = channel["topic"]
                self.channels[channel["topic"]] = channel
                self._sub_of[channel["id"]] = sub
                subscriptions.append({"id": sub, "channelId": channel["id"]})
        elif msg["op"] == "status" and msg["message"].startswith(UNKNOWN_CHANNEL):
            channel = int(msg["message"][len(UNKNOWN_CHANNEL):])
            time.sleep(0.01)
            subscriptions = [{"id": self._sub_of[channel], "channelId": channel}]
        else:
            return
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))


class Robot:
    """The robot side of the session, in step with a :class:`LiveServer` polled in this
    thread: a writer per mapped topic with the recording's types; each sample sent is
    waited for until the node has received it, so a test decides what the node has seen."""

    def __init__(self, path: Path, server: LiveServer, domain: int):
        mapped = [t for t in server.ingest.topics.model_dump().values() if t]
        with path.open("rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            #: (log time, topic, CDR bytes) in log-time order, as ``play`` writes them
            self.messages = [(m.log_time, c.topic, m.data) for _, c, m in
                             reader.iter_messages(topics=mapped, log_time_order=True)]
        bus, self.server = Bus(domain), server
        self.writers = {c.topic: bus.writer(c.topic, summary.schemas[c.schema_id].name,
                                            summary.schemas[c.schema_id].data.decode())
                        for c in summary.channels.values() if c.topic in mapped}
        wait_for(lambda: (server.poll(0.02), all(w.matched for w in self.writers.values()))[1])

    def send(self, messages) -> None:
        for t, topic, data in messages:
            before = sum(self.server.received.values())
            self.writers[topic].write(data, t)
            wait_for(lambda n=before: (self.server.poll(0.01),
                                       sum(self.server.received.values()) > n)[1], 10)


def predictions_reader(domain: int):
    """A robot-side reader of the predictions, on its own participant."""
    ros_type = TOPICS["/hapticguide/prediction"]
    return Bus(domain).reader("/hapticguide/prediction", ros_type, schema_text(ros_type))


def play_read(params: Params, path: Path, domain: int, model: Path,
              vae: Path | None = None) -> dict:
    """Play the session's topics that a node of ``model`` reads at 4x real time, once its
    readers matched."""
    ingest = model_ingest(params.ingest, load_predictor(model, vae, params.ingest))
    read = [t for t in ingest.topics.model_dump().values() if t]
    played = run_play(path, rate=4.0, topics=read, wait_s=60.0, domain_id=domain)
    assert played["acknowledged"] and sorted(played["matched"]) == sorted(read)
    return played


def serve_played(session, model: Path, domain: int, vae: Path | None = None
                 ) -> tuple[dict, dict, list[bytes]]:
    """serve in a thread of this process, the session played into it: serve's summary,
    what was played, and the predictions a robot-side reader received."""
    params, path = session
    stop, result = threading.Event(), {}
    node = threading.Thread(target=lambda: result.update(run_serve(
        model, params.ingest, vae=vae, domain_id=domain, stop=stop, status_every_s=0.5)))
    node.start()
    try:
        wire = predictions_reader(domain)
        start = time.monotonic()
        played = play_read(params, path, domain, model, vae)
        print(f"played {sum(played['published'].values())} samples in "
              f"{time.monotonic() - start:.2f} s")
    finally:
        stop.set()
        node.join(60)
    return result, played, [d for _, d in wire.take()]


def test_played_session_gets_the_offline_answer(session, tiny_rh_model: Path, offline,
                                                capsys) -> None:
    """Every tick accounted for as predict does; the same predictions, byte for byte; a
    status line every ``status_every_s``."""
    summary, expected = offline
    result, played, wire = serve_played(session, tiny_rh_model, DOMAIN)
    assert re.search(r"^status: \d+ samples, \d+ ticks, [1-9]\d* predicted; drops: .+; "
                     r"last tick \d+\.\d\d ms$", capsys.readouterr().out, re.MULTILINE)
    for key in ("ticks", "predicted", "filling_history", "no_recorded_future", "rejected",
                "stream_breaks"):
        assert result[key] == summary[key], key
    assert result["ticks"] == result["predicted"] + result["filling_history"] + \
        result["no_recorded_future"] + sum(result["rejected"].values())
    assert result["received"] == played["published"] and not result["malformed"]
    assert not result["dropped_samples"] and result["clock_jumps"] == 0
    params = session[0]  # R+H reads no depth: the camera's topic is not subscribed
    assert set(result["types"]) == set(played["published"]) and \
        params.ingest.topics.depth not in played["published"]
    # the predictions on the wire are the offline messages, byte for byte
    assert wire == [d for _, d in expected["/hapticguide/prediction"]]
    print(f"{result['tick_ms_median']} ms per tick (median), {result['tick_ms_max']} ms max")


def test_a_depth_model_gets_the_offline_answer(session, tiny_rd_model, tmp_path: Path) -> None:
    """R+D live: depth images decoded off the wire and encoded by the VAE tick by tick give
    predict's predictions; without the VAE the model is refused."""
    model, vae = tiny_rd_model
    summary, expected = predict_offline(session, model, tmp_path / "rd.mcap", vae)
    with pytest.raises(ValueError, match="VAE checkpoint"):
        run_serve(model, session[0].ingest, domain_id=DOMAIN + 6, stop=threading.Event())
    result, played, wire = serve_played(session, model, DOMAIN + 6, vae)
    for key in ("ticks", "predicted", "rejected", "stream_breaks"):
        assert result[key] == summary[key], key
    assert result["received"] == played["published"] and not result["malformed"]
    assert played["published"][session[0].ingest.topics.depth] > 0
    assert wire == [d for _, d in expected["/hapticguide/prediction"]]


def test_cli_serve_in_another_process_records_and_stops_on_sigint(
        session, tiny_rh_model: Path, offline, tmp_path: Path) -> None:
    """The command, across processes over loopback: its recording and what it published
    are predict's messages; SIGINT ends it with the summary."""
    (params, path), (summary, expected) = session, offline
    cfg = tmp_path / "params.yaml"
    cfg.write_text(yaml.safe_dump(params.model_dump(mode="json")))
    proc = subprocess.Popen(
        [sys.executable, "-m", "hapticguide.cli", "--params", str(cfg), "serve", "--model",
         str(tiny_rh_model), "--record", str(tmp_path / "r.mcap"), "--foxglove",
         "--foxglove-port", "0", "--domain", str(DOMAIN + 1)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "serving RH on DDS domain" in line, proc.stderr.read() if proc.poll() else line
        port = int(line.rsplit(":", 1)[1])  # "...; Foxglove on ws://127.0.0.1:<port>"
        view = FoxgloveSubscriber(port)
        view.start()
        wait_for(lambda: set(TOPICS) <= set(view.channels), 10)
        wire = predictions_reader(DOMAIN + 1)
        played = play_read(params, path, DOMAIN + 1, tiny_rh_model)
        mapped = mcap_messages(path, played["published"])
        # the WebSocket delivers after DDS: wait for what the node published while playing
        wait_for(lambda: all(view.messages[t][-1:] == [m[-1][1]] for t, m in mapped.items())
                 and all(len(view.messages[t]) == len(expected[t])
                         for t in TOPICS if t != "/hapticguide/tf"), 30)
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    view.join(10)
    # Foxglove shows the predictions and the inputs read (from when it subscribed)
    assert set(view.channels) == set(TOPICS) | set(mapped)
    for topic, channel in view.channels.items():
        assert (channel["encoding"], channel["schemaEncoding"]) == ("cdr", "ros2msg"), topic
        assert channel["schema"] == schema_text(channel["schemaName"]), topic
    for topic, recorded in mapped.items():
        got = view.messages[topic]
        assert got and got == [d for _, d in recorded[len(recorded) - len(got):]], topic
    for topic in TOPICS:
        want = [d for _, d in expected[topic]]
        if topic == "/hapticguide/tf":  # the last ticks' (no future came) are sent on SIGINT,
            want = want[:max(len(view.messages[topic]), len(want) - params.windows.pred_steps)]
        assert view.messages[topic] == want, topic
    assert f"{summary['ticks']} ticks: {summary['predicted']} predicted" in out
    with (tmp_path / "r.mcap").open("rb") as fh:  # a complete file, with the summary
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert json.loads(meta["hapticguide_serve"]["received"]) == played["published"]
    recorded = mcap_messages(tmp_path / "r.mcap", TOPICS)
    for topic in TOPICS:
        assert recorded[topic] == expected[topic], topic
    assert [d for _, d in wire.take()] == [d for _, d in expected["/hapticguide/prediction"]]


def test_a_wrong_type_on_the_wire_is_counted_not_read(session, tiny_rh_model: Path,
                                                       capsys) -> None:
    params, _ = session
    predictor = load_predictor(tiny_rh_model, None, params.ingest)
    server = LiveServer(predictor, params.ingest, Bus(DOMAIN + 2))
    robot = Bus(DOMAIN + 2)
    topic, ros_type = params.ingest.topics.robot_cmd, "geometry_msgs/msg/PoseStamped"
    robot.writer(topic, ros_type, schema_text(ros_type))
    wait_for(lambda: (server.poll(0.02), server.unexpected)[1], 10)
    assert server.unexpected == {f"{topic} {ros_type}": 1} and topic not in server.readers
    assert f"topic {topic} (robot_cmd) has type '{ros_type}' on the wire; supported" in \
        capsys.readouterr().err
    assert f"unexpected type {topic} {ros_type} 1" in server.status()
    assert server.finish()["unexpected_types"] == {f"{topic} {ros_type}": 1}


def test_malformed_samples_are_counted(session, tiny_rd_model) -> None:
    """Depth images DDS delivers (they fit the type) but the ingest cannot read: counted
    per topic, the node keeps running. (Bytes that do not fit the type at all are refused
    by Cyclone DDS itself, on writing and on receipt.)"""
    params, _ = session
    predictor = load_predictor(*tiny_rd_model, params.ingest)
    server = LiveServer(predictor, params.ingest, Bus(DOMAIN + 3))
    robot = Bus(DOMAIN + 3)
    topic, ros_type = params.ingest.topics.depth, "sensor_msgs/msg/Image"
    writer = robot.writer(topic, ros_type, schema_text(ros_type))
    encode = topic_encoders({topic: ros_type})[topic]
    wait_for(lambda: (server.poll(0.02), writer.matched)[1])
    header = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "camera"}
    for encoding, data in (("bgr8", bytes(48)), ("16UC1", bytes(10))):  # 4 x 4 pixels
        writer.write(encode({"header": header, "height": 4, "width": 4, "encoding": encoding,
                             "is_bigendian": 0, "step": 8, "data": data}))
    assert writer.wait_for_acks(5.0)
    server.poll(0)
    assert server.malformed == {topic: 2} and server.received == {topic: 2}
    assert server.finish()["ticks"] == 0


def test_the_loopback_configuration_is_set_unless_given(monkeypatch) -> None:
    monkeypatch.delenv("CYCLONEDDS_URI", raising=False)
    assert dds.configure() == dds.LOOPBACK_CONFIG == os.environ["CYCLONEDDS_URI"]
    monkeypatch.setenv("CYCLONEDDS_URI", "file:///etc/robot.xml")
    assert dds.configure() == "file:///etc/robot.xml"


def test_the_loopback_configuration_is_the_one_in_force(tmp_path: Path, monkeypatch) -> None:
    """What Cyclone DDS itself reports for a domain these tests join: its configuration
    trace (a second source, appended, that only adds tracing) and the interface it chose."""
    assert os.environ["CYCLONEDDS_URI"] == dds.LOOPBACK_CONFIG
    trace = tmp_path / "cyclonedds.log"
    monkeypatch.setenv("CYCLONEDDS_URI", f"{dds.LOOPBACK_CONFIG},<CycloneDDS><Domain><Tracing>"
                       f"<Verbosity>config</Verbosity><OutputFile>{trace}</OutputFile>"
                       "</Tracing></Domain></CycloneDDS>")
    Bus(DOMAIN + 10)
    lines = trace.read_text().splitlines()
    config = {m[1]: m[2] for m in (re.search(r"config: Domain/(\S+): (.*) \{0\}$", line)
                                   for line in lines) if m}  # {0}: set by the first source
    assert config == {"General/Interfaces/NetworkInterface[@address]": "127.0.0.1",
                      "General/AllowMulticast/#text": "false",
                      "Discovery/Peers/Peer[@Address]": "127.0.0.1",
                      "Discovery/ParticipantIndex/#text": "auto"}
    (chosen,) = [m[1] for m in map(re.compile(r"selected interfaces: (\S+) ").search, lines)
                 if m]
    (listed,) = [line for line in lines if "python: interfaces: " in line]
    assert re.search(rf"\b{re.escape(chosen)} udp/127\.0\.0\.1\(", listed), listed


def test_a_configuration_cyclone_refuses_is_reported(monkeypatch) -> None:
    monkeypatch.setenv("CYCLONEDDS_URI", "<CycloneDDS><Domain><NoSuchSetting/></Domain>"
                                         "</CycloneDDS>")
    with pytest.raises(dds.DdsError, match=r"cannot join DDS domain .* CYCLONEDDS_URI="):
        Bus(DOMAIN + 4)


def test_a_taken_foxglove_port_is_reported() -> None:
    from hapticguide.serving.live_sinks import FoxgloveView

    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        with pytest.raises(ValueError, match=rf"Foxglove server on 127\.0\.0\.1:{port}: .*"
                                             "--foxglove-port"):
            FoxgloveView(TOPICS, port=port)


@pytest.mark.parametrize(("frame", "n"), [("world", 12), ("hapticguide_robot", 8), ("", 1),
                                           ("odom", 0)])
def test_paths_are_encoded_as_ros2_encodes_them(frame: str, n: int) -> None:
    """``path_cdr`` writes the bytes of the ROS 2 encoder (``mcap_ros2``) for the same
    ``nav_msgs/Path``: every frame-id length (each alignment of the poses), negative
    stamps, poses of any sign."""
    rng = np.random.default_rng(n)
    t_ns = int(rng.integers(-2**60, 2**60))  # seconds within int32
    stamps = t_ns + 250_000_000 * np.arange(1, n + 1)
    poses = rng.normal(scale=5.0, size=(n, 3))
    pose_msgs = [{"header": {"stamp": stamp(int(t)), "frame_id": frame},
                  "pose": {"position": {"x": x, "y": y, "z": 0.0},
                           "orientation": dict(zip("xyzw", yaw_to_quaternion(yaw).tolist(),
                                                   strict=True))}}
                 for t, (x, y, yaw) in zip(stamps, poses.tolist(), strict=True)]
    message = {"header": {"stamp": stamp(t_ns), "frame_id": frame}, "poses": pose_msgs}
    encode = topic_encoders({"/path": TOPICS["/hapticguide/prediction"]})["/path"]
    assert path_cdr(t_ns, frame, stamps, poses) == encode(message)


def test_hold_plan_follows_the_differential_drive() -> None:
    k = np.arange(1, 13) * 0.25
    start = np.array([1.0, 2.0, np.pi / 2])
    straight = hold_plan(Tick(0, start, np.zeros(3), np.array([0.4, 0.4])), 12, 0.25, 0.3)
    np.testing.assert_allclose(straight.robot, np.column_stack(
        [np.ones(12), 2 + 0.4 * k, np.full(12, np.pi / 2)]), atol=1e-12)
    spin = hold_plan(Tick(0, start, np.zeros(3), np.array([-0.15, 0.15])), 12, 0.25, 0.3)
    np.testing.assert_allclose(spin.robot[:, :2], np.tile(start[:2], (12, 1)), atol=1e-12)
    np.testing.assert_allclose(spin.robot[:, 2], wrap_angle(np.pi / 2 + k))  # omega 1 rad/s
    arc = hold_plan(Tick(0, start, np.zeros(3), np.array([0.3, 0.6])), 12, 0.25, 0.3)
    r, centre = 0.45, start[:2] + 0.45 * np.array([-1.0, 0.0])  # v 0.45 m/s, omega 1 rad/s
    np.testing.assert_allclose(np.hypot(*(arc.robot[:, :2] - centre).T), r)
    np.testing.assert_allclose(arc.robot[:, 2], wrap_angle(np.pi / 2 + k))
    np.testing.assert_array_equal(arc.wheels, np.tile([0.3, 0.6], (12, 1)))


def test_hold_plan_predicts_at_the_tick(session, tiny_rh_model: Path, offline,
                                        tmp_path: Path) -> None:
    """--plan hold: every ready tick is predicted at once, with the held command as plan;
    no recorded future is waited for or published."""
    (params, path), (summary, _) = session, offline
    stop, result = threading.Event(), {}
    node = threading.Thread(target=lambda: result.update(run_serve(
        tiny_rh_model, params.ingest, plan="hold", record=tmp_path / "hold.mcap",
        domain_id=DOMAIN + 5, stop=stop)))
    node.start()
    try:
        play_read(params, path, DOMAIN + 5, tiny_rh_model)
    finally:
        stop.set()
        node.join(60)
    assert result["no_recorded_future"] == 0
    assert result["predicted"] == summary["predicted"] + summary["no_recorded_future"]
    predictor, expected = load_predictor(tiny_rh_model, None, params.ingest), []
    for tick in ticks_of(synced_ticks(path, params.ingest)[1]):
        if predictor.push(tick):
            plan = hold_plan(tick, 12, 0.25, params.ingest.wheel_base_m)
            expected.append(predictor.predict(plan).world)
    with (tmp_path / "hold.mcap").open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        paths = [m.decoded_message for m in reader.iter_decoded_messages(
            topics=["/hapticguide/prediction"])]
    assert len(paths) == len(expected) == result["predicted"]
    got = [[(p.pose.position.x, p.pose.position.y) for p in msg.poses] for msg in paths]
    np.testing.assert_allclose(got, np.stack(expected)[:, :, :2], rtol=0, atol=1e-12)
    assert not mcap_messages(tmp_path / "hold.mcap", ["/hapticguide/actual"])


def rh_server(session, model: Path, domain: int) -> tuple[LiveServer, Robot]:
    server = LiveServer(load_predictor(model, None, session[0].ingest), session[0].ingest,
                        Bus(domain))
    return server, Robot(session[1], server, domain)


def test_a_stream_that_stops_is_degraded_mode_and_counted(session, tiny_rh_model) -> None:
    """The haptic stream stops halfway: ticks go on without it, the R+H model rejects
    them (``missing haptic``: no prediction until a full history), and the status line
    says so."""
    server, robot = rh_server(session, tiny_rh_model, DOMAIN + 7)
    haptic = session[0].ingest.topics.haptic
    stop = robot.messages[len(robot.messages) // 2][0]
    robot.send(m for m in robot.messages if m[1] != haptic or m[0] < stop)
    s = server.finish()  # the last 12 ticks are handled (and the stop seen) only now
    assert "missing haptic" in server.status()
    assert s["predicted"] > 0 and s["rejected"]["missing haptic"] > 4
    assert s["ticks"] == s["predicted"] + s["filling_history"] + s["no_recorded_future"] + \
        sum(s["rejected"].values())


def test_a_clock_jump_restarts_the_history(session, tiny_rh_model, offline) -> None:
    """The robot's clock goes back to the session's start two thirds in: the live sync
    starts again, the predictor counts a clock jump, and the session sent again from its
    start gets all of predict's predictions."""
    server, robot = rh_server(session, tiny_rh_model, DOMAIN + 8)
    robot.send(robot.messages[: 2 * len(robot.messages) // 3])
    before = server.outcomes["predicted"]
    robot.send(robot.messages)
    s = server.finish()
    assert s["clock_jumps"] == 1 and s["stream_breaks"] == {"clock jump": 1}
    assert s["predicted"] == before + offline[0]["predicted"]
    assert "clock jump (sync) 1" in server.status()


def test_a_late_subscriber_gets_the_predictions_from_then_on(session, tiny_rh_model,
                                                             offline) -> None:
    """A reader that joins once two predictions were published gets every later one."""
    server, robot = rh_server(session, tiny_rh_model, DOMAIN + 9)
    sent = 0
    while server.outcomes["predicted"] < 2:
        assert sent < len(robot.messages), "no prediction before the session's end"
        robot.send(robot.messages[sent: sent + 10])
        sent += 10
    published = server.outcomes["predicted"]
    late = predictions_reader(DOMAIN + 9)
    wait_for(lambda: (server.poll(0.02), server.writers["/hapticguide/prediction"].matched)[1])
    robot.send(robot.messages[sent:])
    server.finish()
    want = [d for _, d in offline[1]["/hapticguide/prediction"]]
    assert 0 < published < len(want)
    assert [d for _, d in late.take()] == want[published:]
