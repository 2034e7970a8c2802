"""Where ``hapticguide serve`` copies messages besides DDS: an MCAP file, a Foxglove view.

Both take the CDR bytes as they went on (or came off) the wire, with their ROS 2 type, so
what is recorded or shown is byte for byte what the robot graph saw; the schemas are the
``ros2msg`` text of :mod:`hapticguide.data.ros2msgs`, which Foxglove and the MCAP
decoders read without a ROS install.
"""

from __future__ import annotations

from pathlib import Path

from mcap.writer import CompressionType, Writer

from hapticguide.data.ros2msgs import schema_text
from hapticguide.serving.replay import register_topics


class McapRecorder:
    """The messages logged, as an MCAP file with the ROS 2 profile."""

    def __init__(self, path: Path, topics: dict[str, str]):
        self.path = Path(path)
        self._fh = self.path.open("wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="hapticguide serve")
        self._channels = register_topics(self._writer, topics)
        self._counts = dict.fromkeys(topics, 0)
        self.metadata: dict[str, str] = {}  # the ``hapticguide_serve`` record: the summary

    def log(self, topic: str, t_ns: int, data: bytes) -> None:
        self._writer.add_message(self._channels[topic], t_ns, data, t_ns, self._counts[topic])
        self._counts[topic] += 1

    def close(self) -> None:
        """Finish the file, with :attr:`metadata` as its ``hapticguide_serve`` record."""
        self._writer.add_metadata("hapticguide_serve", self.metadata)
        self._writer.finish()
        self._fh.close()


class FoxgloveView:
    """A Foxglove WebSocket server on ``host:port`` with one channel per topic logged."""

    def __init__(self, topics: dict[str, str], host: str = "127.0.0.1", port: int = 8765):
        import foxglove  # imported on use: serving without a live view does not load it

        self._foxglove = foxglove
        try:
            self._server = foxglove.start_server(name="hapticguide serve", host=host,
                                                 port=port)
        except RuntimeError as err:  # FoxgloveError: the port is taken, say
            raise ValueError(f"cannot start the Foxglove server on {host}:{port}: {err}; "
                             "choose another port (--foxglove-port)") from None
        self.port = self._server.port
        self._channels: dict = {}
        for topic, ros_type in topics.items():
            self.add_topic(topic, ros_type)

    def add_topic(self, topic: str, ros_type: str) -> None:
        """A channel for ``topic``, shown with the ``ros2msg`` schema of ``ros_type``."""
        schema = self._foxglove.Schema(name=ros_type, encoding="ros2msg",
                                       data=schema_text(ros_type).encode())
        self._channels[topic] = self._foxglove.Channel(topic, message_encoding="cdr",
                                                       schema=schema)

    def log(self, topic: str, t_ns: int, data: bytes) -> None:
        self._channels[topic].log(data, log_time=t_ns)

    def close(self) -> None:
        self._server.stop()
