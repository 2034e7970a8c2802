"""The DDS wire form of ROS 2 messages, checked against real rosbag2 recordings.

``real_*.mcap`` (tests/real_fixtures.py) were recorded by ROS 2 nodes on a real graph; their
message bytes are what those nodes put on the wire. The DDS types generated from the files'
own schemas must read and write exactly those bytes, and a recording played over DDS must
arrive unchanged and decode to what the MCAP ingest reads from the file.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
from real_fixtures import NAV2_MAP, fixture

from hapticguide.data.ingest.streams import pose_xyyaw, read_streams
from hapticguide.serving.dds import LOOPBACK_CONFIG, Bus
from hapticguide.serving.dds_types import dds_topic, dds_type_name, idl_type, ros_type_name
from hapticguide.serving.live_decode import decode
from hapticguide.serving.play import run_play

# DDS on the loopback configuration only, whatever the shell sets (a robot's, say)
os.environ["CYCLONEDDS_URI"] = LOOPBACK_CONFIG
DOMAIN = 100 + (os.getpid() + 50) % 100
FILES = ("real_nav2_turtlebot.mcap", "real_rosbag2_talker.mcap",
         "real_rosbag2_wrong_encoding.mcap")
#: the standard ROS 2 types the pure-Python mcap_ros2 encoder also handles
MCAP_ROS2_ENCODES = ("nav_msgs/", "tf2_msgs/", "geometry_msgs/", "std_msgs/", "rcl_interfaces/")


def test_ros2_dds_names() -> None:
    assert dds_topic("/cmd_vel") == "rt/cmd_vel"
    assert dds_type_name("nav_msgs/msg/Odometry") == "nav_msgs::msg::dds_::Odometry_"
    assert ros_type_name("nav_msgs::msg::dds_::Odometry_") == "nav_msgs/msg/Odometry"


@pytest.mark.parametrize("name", FILES)
def test_generated_types_write_the_recorded_bytes(name: str) -> None:
    """Each message of the recording, read and written again with the DDS type made from
    its schema, comes back with the same bytes, except the alignment padding that ROS 2's
    serializer leaves uninitialised (Cyclone writes zeros there, as mcap_ros2 does)."""
    factory, checked, identical = DecoderFactory(), 0, 0
    kinds, codecs = {}, {}
    with fixture(name).open("rb") as fh:
        for schema, _, message in make_reader(fh).iter_messages():
            if schema.id not in kinds:
                text = schema.data.decode()
                kinds[schema.id] = idl_type(schema.name, text)
                if schema.name.startswith(MCAP_ROS2_ENCODES):
                    codecs[schema.id] = (factory.decoder_for("cdr", schema),
                                         serialize_dynamic(schema.name, text)[schema.name])
            kind, data = kinds[schema.id], message.data
            ours = kind.deserialize(data).serialize()
            assert len(ours) == len(data), schema.name
            differ = np.frombuffer(ours, np.uint8) != np.frombuffer(data, np.uint8)
            assert not np.frombuffer(ours, np.uint8)[differ].any(), schema.name
            assert kind.deserialize(ours) == kind.deserialize(data)
            if schema.id in codecs:
                mcap_decode, mcap_encode = codecs[schema.id]
                assert ours == mcap_encode(mcap_decode(data)), schema.name
            checked += 1
            identical += ours == data
    assert checked > 5 and identical > 0.8 * checked


def test_a_played_recording_arrives_unchanged_and_decodes_as_ingest_reads_it() -> None:
    path = fixture("real_nav2_turtlebot.mcap")
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    types = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    recorded = {}
    for topic in ("/odom", "/amcl_pose"):
        with path.open("rb") as fh:
            recorded[topic] = [m.data for _, _, m in make_reader(fh).iter_messages(
                topics=[topic], log_time_order=True)]
    robot = Bus(DOMAIN)
    readers = {t: robot.reader(t, types[t].name, types[t].data.decode()) for t in recorded}
    played = run_play(path, rate=400.0, topics=list(recorded), wait_s=30.0,
                      domain_id=DOMAIN)
    assert played["acknowledged"] and played["published"] == {
        t: len(d) for t, d in recorded.items()}
    received = {t: [data for _, data in r.take()] for t, r in readers.items()}
    assert received == recorded

    streams = read_streams(path, NAV2_MAP).streams
    for stream, topic in (("robot_pose", "/odom"), ("robot_cmd", "/odom"),
                          ("human_pose", "/amcl_pose")):
        got = [decode(stream, types[topic].name, d, (64, 48)) for d in received[topic]]
        ref = streams[stream]
        values = pose_xyyaw(ref) if stream.endswith("pose") else ref.values
        np.testing.assert_array_equal([t for t, _ in got], ref.t_ns)
        np.testing.assert_array_equal(np.stack([v for _, v in got]), values)


def test_unknown_definitions_are_named() -> None:
    from hapticguide.serving.dds_types import MessageTypeError

    with pytest.raises(MessageTypeError, match="lacks the definition of my_msgs/Missing"):
        idl_type("my_msgs/msg/Thing", "Missing part\n")
    with pytest.raises(MessageTypeError, match="not a ROS 2 message type"):
        idl_type("Thing", "int32 a\n")



def test_cli_play(tmp_path, capsys: pytest.CaptureFixture) -> None:
    from hapticguide import cli

    args = ["--rate", "100", "--wait", "0", "--domain", str(DOMAIN + 1)]
    assert cli.main(["play", str(fixture("real_rosbag2_talker.mcap")), *args]) == 0
    assert "published 20 messages on 2 topics" in capsys.readouterr().out
    assert cli.main(["play", str(fixture("real_rosbag2_wrong_encoding.mcap")), *args]) == 0
    assert "skipped (not CDR) ['/array_topic', '/test_topic']" in capsys.readouterr().out
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    assert cli.main(["play", str(junk), *args]) == 2
    assert "junk.mcap: cannot read the recording" in capsys.readouterr().err
