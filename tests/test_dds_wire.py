"""The DDS wire form of ROS 2 messages, checked against real rosbag2 recordings.

``real_*.mcap`` (tests/real_fixtures.py) were recorded by ROS 2 nodes on a real graph; their
message bytes are what those nodes put on the wire. The DDS types generated from the files'
own schemas must read and write exactly those bytes, and a recording played over DDS must
arrive unchanged and decode to what the MCAP ingest reads from the file.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from typing import Annotated, Any, get_args, get_origin, get_type_hints

import numpy as np
import pytest
from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as idl
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
from real_fixtures import NAV2_MAP, fixture

from hapticguide.data.ingest.streams import (
    pose_xyyaw,
    read_streams,
    stream_names,
    supported_types,
)
from hapticguide.data.ros2msgs import schema_text
from hapticguide.serving.dds import LOOPBACK_CONFIG, Bus
from hapticguide.serving.dds_types import dds_topic, dds_type_name, idl_type, ros_type_name
from hapticguide.serving.live_decode import decode
from hapticguide.serving.play import run_play
from hapticguide.serving.replay import TOPICS

# DDS on the loopback configuration only, whatever the shell sets (a robot's, say)
os.environ["CYCLONEDDS_URI"] = LOOPBACK_CONFIG
DOMAIN = 100 + (os.getpid() + 50) % 100
FILES = ("real_nav2_turtlebot.mcap", "real_rosbag2_talker.mcap",
         "real_rosbag2_wrong_encoding.mcap")
#: the standard ROS 2 types the pure-Python mcap_ros2 encoder also handles
MCAP_ROS2_ENCODES = ("nav_msgs/", "tf2_msgs/", "geometry_msgs/", "std_msgs/", "rcl_interfaces/")


#: every type serve reads (any the ingest supports for a stream) or writes
WIRE_TYPES = sorted({t for s in stream_names() for t in supported_types(s)}
                    | set(TOPICS.values()))


def filled(hint: Any, counter: Iterator[int]) -> Any:
    """A value of the IDL type ``hint`` with every member set and no two numbers alike
    (sequences of 3 items): a message no default-valued field can hide a mismatch in."""
    if isinstance(hint, type) and issubclass(hint, IdlStruct):
        return hint(**{k: filled(h, counter)
                       for k, h in get_type_hints(hint, include_extras=True).items()})
    if get_origin(hint) is Annotated:
        base, holder = get_args(hint)[:2]
        if isinstance(holder, idl.array | idl.sequence):
            n = holder.length if isinstance(holder, idl.array) else 3
            return [filled(holder.subtype, counter) for _ in range(n)]
        hint = base  # a primitive of a given width: uint32, float32, ...
    if hint is str:
        return f"frame_{next(counter)}"
    if hint is bool:
        return True
    value = next(counter) % 100  # fits int8 and uint8
    return value + 0.25 if hint is float else value  # x.25: exact in float32 too


@pytest.mark.parametrize("ros_type", WIRE_TYPES)
def test_dds_bytes_are_the_mcap_ros2_writers(ros_type: str) -> None:
    """A message of each type, serialized by Cyclone DDS with the type made from the
    ``ros2msg`` text, has exactly the bytes the MCAP ROS 2 writer (mcap_ros2, the encoder
    of ``predict`` and ``--record``) produces for the same message, and reads back as it."""
    text = schema_text(ros_type)
    kind = idl_type(ros_type, text)
    sample = filled(kind, itertools.count(1))
    ours = sample.serialize()
    schema = Schema(id=1, name=ros_type, encoding="ros2msg", data=text.encode())
    as_read = DecoderFactory().decoder_for("cdr", schema)(ours)
    assert serialize_dynamic(ros_type, text)[ros_type](as_read) == ours
    assert kind.deserialize(ours) == sample


def test_every_wire_type_crosses_dds_unchanged() -> None:
    """The same messages written and taken over loopback DDS, one topic per type."""
    bus, sent, readers, writers = Bus(DOMAIN + 2), {}, {}, {}
    for i, ros_type in enumerate(WIRE_TYPES):
        topic, text = f"/wire/t{i}", schema_text(ros_type)
        readers[topic] = bus.reader(topic, ros_type, text)
        writers[topic] = bus.writer(topic, ros_type, text)
        sent[topic] = filled(idl_type(ros_type, text), itertools.count(i)).serialize()
    for topic, data in sent.items():
        writers[topic].write(data)
        assert writers[topic].wait_for_acks(5.0), topic
    assert {t: [d for _, d in r.take()] for t, r in readers.items()} == \
        {t: [d] for t, d in sent.items()}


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
