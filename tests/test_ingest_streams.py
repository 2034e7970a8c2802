"""Reading logical streams through the topic map, on simulated and real recordings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from real_fixtures import NAV2_MAP, fixture

from hapticguide.cli import main
from hapticguide.config import TopicMap
from hapticguide.data.ingest.inspect import inspect_file
from hapticguide.data.ingest.streams import IngestError, pose_xyyaw, read_streams


def test_sim_session_streams(tiny_run):
    params, results = tiny_run
    streams = read_streams(Path(results[0].path), params.ingest.topics.model_dump()).streams
    assert set(streams) == {"robot_pose", "human_pose", "robot_cmd", "haptic", "depth"}
    assert streams["robot_pose"].rate_hz == pytest.approx(100, rel=0.05)
    assert streams["robot_cmd"].rate_hz == pytest.approx(10, rel=0.05)
    assert streams["depth"].rate_hz == pytest.approx(4, rel=0.1)
    for s in streams.values():
        assert np.all(np.diff(s.t_ns) > 0)
    pose = pose_xyyaw(streams["human_pose"])
    assert np.all(np.abs(pose[:, 2]) <= np.pi)
    assert np.all((pose[:, :2] > 0) & (pose[:, :2] < params.sim.room_m))


def test_nav2_bag_ingests_with_topic_map():
    streams = read_streams(fixture("real_nav2_turtlebot.mcap"), NAV2_MAP).streams
    assert set(streams) == {"robot_pose", "human_pose", "robot_cmd"}
    assert streams["robot_pose"].msg_type == "nav_msgs/msg/Odometry"
    assert streams["human_pose"].msg_type == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert streams["robot_cmd"].values.shape[1] == 2
    assert streams["robot_pose"].t_ns.size == streams["robot_cmd"].t_ns.size > 1000


def test_wrong_message_type_lists_supported():
    path = fixture("real_rosbag2_talker.mcap")
    with pytest.raises(IngestError, match=r"std_msgs/msg/String.*supported for robot_pose.*"
                                          r"nav_msgs/msg/Odometry") as err:
        read_streams(path, {**NAV2_MAP, "robot_pose": "/topic"})
    assert str(path) in str(err.value)


def test_wrong_encoding_is_named():
    with pytest.raises(IngestError, match="'wrong_format'"):
        read_streams(fixture("real_rosbag2_wrong_encoding.mcap"),
                     {**NAV2_MAP, "robot_pose": "/test_topic"})


def test_missing_required_topic_names_stream_and_topics_present():
    with pytest.raises(IngestError, match=r"'robot_pose' \(topic '/odom'\) is missing.*/rosout"):
        read_streams(fixture("real_rosbag2_talker.mcap"), NAV2_MAP)


def test_missing_optional_modality_is_absent_not_invented(tiny_run):
    params, results = tiny_run
    topics = {**params.ingest.topics.model_dump(), "haptic": "/no/such/topic"}
    streams = read_streams(Path(results[0].path), topics).streams
    assert "haptic" not in streams and "depth" in streams


def test_inspect_reports_streams_and_mapping(capsys):
    text = inspect_file(fixture("real_nav2_turtlebot.mcap"), TopicMap(**NAV2_MAP))
    assert "nav_msgs/msg/Odometry" in text
    assert "robot_pose  <- /odom" in text and "ok (nav_msgs/msg/Odometry)" in text
    assert "not mapped" in text
    assert main(["inspect", str(fixture("real_rosbag2_wrong_encoding.mcap"))]) == 0
    assert "MISSING from file" in capsys.readouterr().out
