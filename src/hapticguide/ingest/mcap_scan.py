"""One sequential pass over an MCAP file that survives damage a crashed recorder leaves.

The seeking reader needs the summary at the end of the file; a recorder that crashed never
wrote it. This scanner reads records front to back instead, validates each chunk's CRC
itself, and keeps going past a corrupt chunk. What was lost is returned as a
:class:`Damage` record so the sync report can account for it:

* **truncated file**: every complete chunk is used; the partial record at the end is not.
* **corrupt chunk** (CRC mismatch or undecodable compression): skipped, its time range
  reported.

Messages are handed to per-topic callbacks as they are read, so large payloads (depth
frames) can be reduced on the fly and memory stays bounded whatever the session length.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

MAGIC = b"\x89MCAP0\r\n"
OnMessage = Callable[[int, int, bytes], None]  # (file sequence number, log time, data)


@dataclass
class Damage:
    """What a scan could not read."""

    truncated: bool = False
    truncated_at_byte: int | None = None
    corrupt_chunks: list[dict] = field(default_factory=list)
    file_bytes: int = 0

    @property
    def damaged(self) -> bool:
        return self.truncated or bool(self.corrupt_chunks)

    def describe(self) -> str:
        parts = []
        if self.truncated:
            parts.append(f"truncated at byte {self.truncated_at_byte} of {self.file_bytes} "
                         "(recorder stopped before the summary); complete chunks salvaged")
        if self.corrupt_chunks:
            parts.append(f"{len(self.corrupt_chunks)} corrupt chunk(s) skipped")
        return "; ".join(parts)


@dataclass
class ScanResult:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    metadata: dict[str, dict[str, str]]
    damage: Damage
    messages: dict[str, int]  # per topic, messages delivered


class NotMcapError(ValueError):
    pass


def scan(path: Path, on_message: dict[str, OnMessage]) -> ScanResult:
    """Read ``path`` front to back, calling ``on_message[topic](seq, log_time, data)``.

    ``seq`` numbers messages in file order across all topics: the order a recorder wrote
    them, which is what reveals a clock that jumped back.
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    damage = Damage(file_bytes=path.stat().st_size)
    counts: dict[str, int] = {}
    pending: dict[int, list[Message]] = {}  # messages seen before their channel record
    seq = [0]  # position of each message in the file, across topics

    def deliver(msg: Message) -> None:
        ch = channels.get(msg.channel_id)
        if ch is None:
            pending.setdefault(msg.channel_id, []).append(msg)
            return
        cb = on_message.get(ch.topic)
        if cb is not None:
            cb(seq[0], msg.log_time, msg.data)
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
        seq[0] += 1

    def register(rec: Schema | Channel) -> None:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        else:
            channels[rec.id] = rec
            for msg in pending.pop(rec.id, []):
                deliver(msg)

    with path.open("rb") as fh:
        if fh.read(len(MAGIC)) != MAGIC:
            raise NotMcapError("not an MCAP file (bad magic bytes)")
        fh.seek(0)
        reader = StreamReader(fh, emit_chunks=True, validate_crcs=False)
        chunk_no = 0
        try:
            for rec in reader.records:
                if isinstance(rec, Chunk):
                    chunk_no += 1
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception as err:  # CRC mismatch, zstd/lz4 corruption, bad records
                        damage.corrupt_chunks.append({
                            "chunk": chunk_no, "reason": str(err) or type(err).__name__,
                            "start_ns": rec.message_start_time, "end_ns": rec.message_end_time,
                        })
                        continue
                    for r in inner:
                        if isinstance(r, Schema | Channel):
                            register(r)
                        elif isinstance(r, Message):
                            deliver(r)
                elif isinstance(rec, Schema | Channel):
                    register(rec)
                elif isinstance(rec, Message):
                    deliver(rec)
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
        except (McapError, EOFError, struct.error, ValueError):
            damage.truncated, damage.truncated_at_byte = True, fh.tell()
    return ScanResult(schemas, channels, metadata, damage, counts)
