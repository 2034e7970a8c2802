"""ROS 2 topics over Cyclone DDS as raw CDR bytes: one participant, its readers and writers.

Samples cross this module as the CDR bytes a ROS 2 node puts on the wire (and rosbag2 in
MCAP), encapsulation header included: the readers hand them to the ingest's decoders and
the writers take them from the MCAP writer's encoder, so live and offline data share one
decoding and one encoding path. The binding's :class:`~cyclonedds.pub.DataWriter` and
:class:`~cyclonedds.sub.DataReader` (de)serialize Python objects in Python; here the
endpoints call the same C-layer functions they call afterwards (``ddspy_write_ts``,
``ddspy_take``) with the bytes directly. Types are described by
:func:`hapticguide.serving.dds_types.idl_type`.

Quality of service: reliable, as ROS 2's default. Readers, and the writers of a played
recording, keep all history, so that a recording played faster than real time never has
samples overwritten before a busy reader took them; the node's own outputs keep the last
:data:`LATEST_DEPTH` per topic, so a slow subscriber never blocks the node. (History is not
part of DDS QoS matching: ROS 2's keep-last endpoints match both.)

Network: unless ``CYCLONEDDS_URI`` is set, :func:`configure` points Cyclone DDS at
:data:`LOOPBACK_CONFIG` (the interface of 127.0.0.1 only, no multicast, unicast discovery
of 127.0.0.1, automatic participant index), so examples never reach the network; tests and
benchmarks set it whatever the environment says. To talk to a robot, set
``CYCLONEDDS_URI`` to that robot graph's configuration before starting.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

from cyclonedds._clayer import ddspy_take, ddspy_write_ts
from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication
from cyclonedds.core import (
    DDSException,
    InstanceState,
    ReadCondition,
    SampleState,
    ViewState,
    WaitSet,
)
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from hapticguide.serving.dds_types import dds_topic, idl_type, ros_type_name

LOOPBACK_CONFIG = (
    "<CycloneDDS><Domain><General><Interfaces><NetworkInterface address=\"127.0.0.1\"/>"
    "</Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery><Peers>"
    "<Peer address=\"127.0.0.1\"/></Peers><ParticipantIndex>auto</ParticipantIndex>"
    "</Discovery></Domain></CycloneDDS>"
)
QOS = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepAll)
LATEST_DEPTH = 16
LATEST_QOS = Qos(Policy.Reliability.Reliable(duration(seconds=1)),
                 Policy.History.KeepLast(LATEST_DEPTH))
_ANY = SampleState.Any | ViewState.Any | InstanceState.Any
_TAKE_BATCH = 256


def configure() -> str:
    """The Cyclone DDS configuration in use: ``CYCLONEDDS_URI``, set to
    :data:`LOOPBACK_CONFIG` when the environment gives none. Call before the first
    participant (Cyclone reads the variable once, when its domain starts)."""
    return os.environ.setdefault("CYCLONEDDS_URI", LOOPBACK_CONFIG)


class DdsError(ValueError):
    """DDS could not start (usually a configuration Cyclone DDS refuses)."""


@dataclass(frozen=True)
class Publication:
    """A writer seen in discovery: its ROS 2 topic and type."""

    topic: str
    ros_type: str


class RawWriter:
    """Writes CDR bytes of one ROS 2 topic."""

    def __init__(self, writer: DataWriter, topic: str):
        self._writer, self.topic = writer, topic

    def write(self, data: bytes, t_ns: int | None = None) -> None:
        """Publish one sample; ``t_ns``: its DDS source timestamp (default: now)."""
        ret = ddspy_write_ts(self._writer._ref, data, time.time_ns() if t_ns is None else t_ns)
        if ret < 0:
            raise OSError(f"DDS write on {self.topic} failed (return code {ret})")

    @property
    def matched(self) -> int:
        """Readers currently matched."""
        return self._writer.get_publication_matched_status().current_count

    def wait_for_acks(self, timeout_s: float) -> bool:
        """Whether every matched reader acknowledged every sample within ``timeout_s``."""
        return self._writer.wait_for_acks(duration(seconds=timeout_s))


class RawReader:
    """Takes CDR bytes of one ROS 2 topic."""

    def __init__(self, reader: DataReader, topic: str, ros_type: str):
        self._reader, self.topic, self.ros_type = reader, topic, ros_type

    def take(self) -> list[tuple[int, bytes]]:
        """Every sample received and not yet taken: ``(source timestamp ns, CDR bytes)``."""
        out: list[tuple[int, bytes]] = []
        while True:
            got = ddspy_take(self._reader._ref, _ANY, _TAKE_BATCH)
            if isinstance(got, int):
                raise OSError(f"DDS take on {self.topic} failed (return code {got})")
            out += [(info.source_timestamp, data) for data, info in got if info.valid_data]
            if len(got) < _TAKE_BATCH:
                return out


class Bus:
    """One DDS participant with raw endpoints on ROS 2 topics, and discovery of writers."""

    def __init__(self, domain_id: int = 0):
        config = configure()
        try:
            self.participant = DomainParticipant(domain_id)
        except DDSException as err:
            raise DdsError(f"cannot join DDS domain {domain_id} with CYCLONEDDS_URI="
                           f"{config!r}: {err} (Cyclone DDS logs the reason above)") from None
        self._topics: dict[str, Topic] = {}
        self._discovery = BuiltinDataReader(self.participant, BuiltinTopicDcpsPublication)
        self._waitset = WaitSet(self.participant)
        self._waitset.attach(ReadCondition(self._discovery, _ANY))

    def _topic(self, topic: str, ros_type: str, schema: str) -> Topic:
        if topic not in self._topics:
            self._topics[topic] = Topic(self.participant, dds_topic(topic),
                                        idl_type(ros_type, schema), qos=QOS)
        return self._topics[topic]

    def writer(self, topic: str, ros_type: str, schema: str, *,
               keep_all: bool = True) -> RawWriter:
        """A writer of ``topic`` (``ros_type`` with its ``ros2msg`` ``schema`` text);
        ``keep_all=False``: keep only the latest samples (module docstring)."""
        return RawWriter(DataWriter(self.participant, self._topic(topic, ros_type, schema),
                                    qos=QOS if keep_all else LATEST_QOS), topic)

    def reader(self, topic: str, ros_type: str, schema: str) -> RawReader:
        """A reader of ``topic``; :meth:`wait` also wakes when it has data."""
        reader = DataReader(self.participant, self._topic(topic, ros_type, schema), qos=QOS)
        self._waitset.attach(ReadCondition(reader, _ANY))
        return RawReader(reader, topic, ros_type)

    def publications(self) -> list[Publication]:
        """Writers on ROS 2 topics (``rt/...``) discovered since the last call, this
        participant's own included."""
        out = []
        for s in self._discovery.take(N=_TAKE_BATCH):
            name = getattr(s, "topic_name", None) or ""  # none: a writer that went away
            if name.startswith("rt/"):
                out.append(Publication("/" + name[3:], ros_type_name(s.type_name)))
        return out

    def wait(self, timeout_s: float) -> None:
        """Block until a reader has data or a writer was discovered, at most ``timeout_s``."""
        self._waitset.wait(duration(seconds=timeout_s))
