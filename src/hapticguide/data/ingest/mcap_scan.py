"""One sequential pass over an MCAP file that survives damage a crashed recorder leaves.

The seeking reader needs the summary at the end of the file; a recorder that crashed never
wrote it. This scanner reads records front to back instead, validates each chunk's CRC
itself, and keeps going past a corrupt chunk. What was lost is returned as a
:class:`Damage` record so the sync report can account for it:

* **truncated file**: every complete chunk is used; the partial record at the end is not.
* **corrupt chunk** (CRC mismatch or undecodable compression): skipped, its time range
  reported.
* **lost records**: when the file has a summary, what the scan read is reconciled with it.
  A chunk the summary's chunk index lists that the scan did not read as a chunk (a damaged
  opcode makes it an unknown record, skipped by its length) is reported like a corrupt
  chunk, and any difference between the summary's message counts (statistics record) and
  the messages read is reported per topic.

Messages are handed to per-topic callbacks as they are read, so large payloads (depth
frames) can be reduced on the fly and memory stays bounded whatever the session length.

Speed: the chunks and the messages in them are parsed here with :mod:`struct` on the
record bytes (the ``mcap`` package builds one Python object per record through a byte
stream, which cost more than decompressing). A message is handed over as a ``memoryview``
into its decompressed chunk, without a copy. The file is memory-mapped, so chunks are
decompressed straight from the page cache (no read into a buffer first), into one buffer
reused from chunk to chunk (:class:`_Chunks`). Messages of topics nobody asked for are
only counted. Records the pipeline never uses (message indexes, attachments) are skipped
by their length, unread. The rare schema, channel, metadata, statistics and chunk-index
records are still parsed by ``mcap``'s own readers.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Metadata, Schema, Statistics
from mcap.stream_reader import CRCValidationError

try:  # optional, as in ``mcap`` itself: only needed for lz4-compressed chunks
    import lz4.frame as lz4
except ImportError:  # pragma: no cover - depends on the environment
    lz4 = None

MAGIC = b"\x89MCAP0\r\n"
# (file sequence number, log time, data). ``data`` is a view into a buffer the scan reuses
# for the next chunk: valid during the call only, so a callback that keeps it copies it.
OnMessage = Callable[[int, int, memoryview | bytes], None]
RECORD_SIZE_LIMIT = 4 * 2**30  # as ``mcap.StreamReader``: a longer record is garbage
_HEAD = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<H4xQ")  # channel id, (sequence), log time; publish time follows
_MSG_FIXED = 22  # channel id, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_U64 = struct.Struct("<Q")
_TIMES = struct.Struct("<QQ")  # a chunk's message start and end time
_MESSAGE, _CHANNEL, _SCHEMA = int(Opcode.MESSAGE), int(Opcode.CHANNEL), int(Opcode.SCHEMA)
_CHUNK_OP, _METADATA, _FOOTER = int(Opcode.CHUNK), int(Opcode.METADATA), int(Opcode.FOOTER)
_STATISTICS, _CHUNK_INDEX = int(Opcode.STATISTICS), int(Opcode.CHUNK_INDEX)
# top-level records the scan reads; all others are skipped by their length
_READ = frozenset({_CHUNK_OP, _MESSAGE, _SCHEMA, _CHANNEL, _METADATA, _FOOTER, _STATISTICS,
                   _CHUNK_INDEX})
# file pages read are given back to the OS (they stay in the page cache) every so often
_RELEASE_BYTES = 16 * 2**20


@dataclass
class Damage:
    """What a scan could not read."""

    truncated: bool = False
    truncated_at_byte: int | None = None
    corrupt_chunks: list[dict] = field(default_factory=list)
    file_bytes: int = 0
    messages_listed: int | None = None  # the summary's statistics record, when there is one
    messages_read: int = 0
    count_mismatch: dict[str, dict[str, int]] = field(default_factory=dict)  # topic -> counts

    @property
    def damaged(self) -> bool:
        return self.truncated or bool(self.corrupt_chunks) or bool(self.count_mismatch)

    def describe(self) -> str:
        parts = []
        if self.truncated:
            parts.append(f"truncated at byte {self.truncated_at_byte} of {self.file_bytes} "
                         "(recorder stopped before the summary); complete chunks salvaged")
        if self.corrupt_chunks:
            parts.append(f"{len(self.corrupt_chunks)} corrupt chunk(s) skipped")
        if self.count_mismatch:
            topics = ", ".join(f"{t} {c['read']} of {c['listed']}"
                               for t, c in sorted(self.count_mismatch.items()))
            parts.append(f"the summary lists {self.messages_listed} messages, the scan read "
                         f"{self.messages_read} ({topics})")
        return "; ".join(parts)

    def to_dict(self) -> dict:
        """The sync report's ``damage`` entry (data/README.md)."""
        return {"truncated": self.truncated, "truncated_at_byte": self.truncated_at_byte,
                "corrupt_chunks": self.corrupt_chunks, "messages_listed": self.messages_listed,
                "messages_read": self.messages_read, "count_mismatch": self.count_mismatch}


@dataclass
class ScanResult:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    metadata: dict[str, dict[str, str]]
    damage: Damage
    messages: dict[str, int]  # per topic, messages delivered


class NotMcapError(ValueError):
    pass


class _CallbackError(Exception):
    """Carries an exception a caller's callback raised out of the scan, where it must not be
    taken for file damage (a bad depth encoding is not a truncated file)."""


# A chunk's content, parsed before anything in it is used (a corrupt chunk is skipped
# whole): schema and channel records, and messages as (channel id, log time, start, end)
# byte offsets into the chunk's records.
_Parsed = list[Schema | Channel | tuple[int, int, int, int]]


def _stream(body: bytes | memoryview) -> ReadDataStream:
    return ReadDataStream(BytesIO(body))


class _Chunks:
    """Decompresses and CRC-checks chunks into one output buffer reused for all of them.

    A fresh buffer per chunk (``zstandard.decompress``) costs a third more than the
    decompression itself: every new megabyte is page-faulted in. So what :meth:`records`
    returns is valid only until its next call.
    """

    def __init__(self) -> None:
        self.dctx = zstandard.ZstdDecompressor()
        self.out = bytearray()

    def records(self, body: memoryview) -> tuple[memoryview, _Parsed]:
        """Decompress and CRC-check a Chunk record's body; parse the records in it.

        Errors are those of ``mcap``'s ``breakup_chunk(validate_crc=True)`` for the same
        damage (:class:`CRCValidationError`, ``zstandard.ZstdError``, ...), so a skipped
        chunk is reported with the same reason.
        """
        start_ns, end_ns, size, crc, n = _CHUNK.unpack_from(body, 0)
        compression = str(body[32:32 + n], "utf-8")
        (length,) = _U64.unpack_from(body, 32 + n)
        start = 40 + n
        if start + length > len(body):
            raise McapError(f"chunk records ({length} bytes) overrun the chunk record")
        payload = body[start:start + length]
        if compression == "zstd":
            data = self._zstd(payload, size)
        elif compression == "lz4":
            if lz4 is None:
                raise McapError("unsupported compression type lz4 (install lz4)")
            data = memoryview(lz4.decompress(payload))
        elif compression == "":
            data = payload
        else:
            raise McapError(f"unsupported compression type {compression!r}")
        if crc != 0:
            actual = zlib.crc32(data)
            if actual != crc:
                chunk = Chunk(compression=compression, data=b"", message_end_time=end_ns,
                              message_start_time=start_ns, uncompressed_crc=crc,
                              uncompressed_size=size)
                raise CRCValidationError(expected=crc, actual=actual, record=chunk)
        return data, _parse_records(data)

    def _zstd(self, payload: memoryview, size: int) -> memoryview:
        """Decompress a frame of ``size`` bytes into the reused output buffer.

        Anything unusual (a frame header that does not say ``size``, a frame that ends
        early or fails) goes to the one-shot ``decompress`` that ``mcap`` uses, so damaged
        chunks fail with the same error as before, and odd-but-valid ones still decode.
        """
        try:
            declared = zstandard.frame_content_size(payload)
        except zstandard.ZstdError:
            declared = -1
        if declared == size:
            if len(self.out) < size:
                self.out = bytearray(size)  # a new one: views of the old may still be alive
            view = memoryview(self.out)[:size]
            done = 0
            try:
                with self.dctx.stream_reader(payload) as reader:
                    while done < size and (got := reader.readinto(view[done:])):
                        done += got
            except zstandard.ZstdError:
                done = -1
            if done == size:
                return view
        return memoryview(self.dctx.decompress(payload, max_output_size=size))


def _parse_records(data: bytes | memoryview) -> _Parsed:
    """The schema, channel and message records of a decompressed chunk, in order."""
    out: _Parsed = []
    pos, end = 0, len(data)
    head, msg = _HEAD.unpack_from, _MSG.unpack_from
    while pos < end:
        op, length = head(data, pos)
        pos += 9
        stop = pos + length
        if stop > end:
            raise McapError(f"record of {length} bytes overruns its chunk")
        if op == _MESSAGE:
            if length < _MSG_FIXED:
                raise McapError(f"message record of {length} bytes")
            channel_id, log_time = msg(data, pos)
            out.append((channel_id, log_time, pos + _MSG_FIXED, stop))
        elif op == _CHANNEL:
            out.append(Channel.read(_stream(data[pos:stop])))
        elif op == _SCHEMA:
            out.append(Schema.read(_stream(data[pos:stop])))
        pos = stop  # other record types inside a chunk are skipped
    return out


def _guarded(fn: Callable, *args) -> None:
    """``fn(*args)``, any exception wrapped as :class:`_CallbackError`.

    Used around :func:`scan`'s ``deliver`` / ``register``, which raise only through the
    callbacks: one ``try`` per chunk or record, not per message.
    """
    try:
        fn(*args)
    except Exception as err:
        raise _CallbackError from err


def scan(path: Path, on_message: dict[str, OnMessage]) -> ScanResult:
    """Read ``path`` front to back, calling ``on_message[topic](seq, log_time, data)``.

    ``seq`` numbers messages in file order across all topics: the order a recorder wrote
    them, which is what reveals a clock that jumped back. An exception a callback raises
    ends the scan and propagates unchanged.
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    damage = Damage(file_bytes=path.stat().st_size)
    # messages seen before their channel record: (log time, a copy of the data)
    pending: dict[int, list[tuple[int, bytes]]] = {}
    seq = 0  # position of each message in the file, across topics
    # channel id -> [callback of its topic or None, messages delivered, topic, messages
    # read, channel id]: one lookup per message
    route: dict[int, list] = {}
    chunk_offsets: set[int] = set()  # where the chunks the scan met start
    listed: dict[str, Statistics | list[ChunkIndex]] = {"index": []}  # the summary's view
    targets: list[list] = []  # every such list, for the counts per topic

    def register(rec: Schema | Channel) -> None:
        nonlocal seq
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
            return
        channels[rec.id] = rec
        target = route.get(rec.id)
        if target is None or target[2] != rec.topic:  # not a repeat (as in the summary)
            target = route[rec.id] = [on_message.get(rec.topic), 0, rec.topic, 0, rec.id]
            targets.append(target)
        for log_time, data in pending.pop(rec.id, []):
            if target[0] is not None:
                target[0](seq, log_time, data)
                target[1] += 1
            target[3] += 1
            seq += 1

    def deliver(records: _Parsed, data: memoryview) -> None:
        nonlocal seq
        for rec in records:
            if not isinstance(rec, tuple):
                register(rec)
                continue
            channel_id, log_time, start, stop = rec
            target = route.get(channel_id)
            if target is None:
                pending.setdefault(channel_id, []).append((log_time, bytes(data[start:stop])))
                continue
            if target[0] is not None:
                target[0](seq, log_time, data[start:stop])
                target[1] += 1
            target[3] += 1
            seq += 1

    with path.open("rb") as fh:
        if fh.read(len(MAGIC)) != MAGIC:
            raise NotMcapError("not an MCAP file (bad magic bytes)")
        mapped = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    mem = memoryview(mapped)
    size, pos, released = len(mem), len(MAGIC), 0  # pos: bytes read so far
    chunks = _Chunks()
    chunk_no = 0
    try:
        while True:
            if pos + 9 > size:
                pos = size
                raise EOFError("file ends before the footer")
            op, length = _HEAD.unpack_from(mem, pos)
            pos += 9
            if length > RECORD_SIZE_LIMIT:
                raise McapError(f"record (opcode {op}) of {length} bytes exceeds the size limit")
            start, pos = pos, pos + length
            if pos > size:
                pos = size
                raise EOFError("file ends inside a record")
            if op not in _READ:
                continue
            body = mem[start:pos]
            if op == _CHUNK_OP:
                chunk_no += 1
                chunk_offsets.add(start - 9)
                try:
                    data, records = chunks.records(body)
                except Exception as err:  # CRC mismatch, zstd/lz4 corruption, bad records
                    times = _TIMES.unpack_from(body) if length >= 16 else (None, None)
                    damage.corrupt_chunks.append({
                        "chunk": chunk_no, "reason": str(err) or type(err).__name__,
                        "start_ns": times[0], "end_ns": times[1],
                    })
                    continue
                _guarded(deliver, records, data)
                if pos - released >= _RELEASE_BYTES:  # keep RSS flat on long sessions
                    upto = pos - pos % mmap.PAGESIZE
                    mapped.madvise(mmap.MADV_DONTNEED, released, upto - released)
                    released = upto
            elif op == _MESSAGE:  # outside any chunk
                if length < _MSG_FIXED:
                    raise McapError(f"message record of {length} bytes")
                channel_id, log_time = _MSG.unpack_from(body, 0)
                _guarded(deliver, [(channel_id, log_time, _MSG_FIXED, length)], body)
            elif op == _METADATA:
                rec = Metadata.read(_stream(body))
                metadata[rec.name] = dict(rec.metadata)
            elif op == _STATISTICS:
                listed["statistics"] = Statistics.read(_stream(body))
            elif op == _CHUNK_INDEX:
                listed["index"].append(ChunkIndex.read(_stream(body)))
            elif op == _FOOTER:
                pos = min(pos + len(MAGIC), size)
                if mem[pos - len(MAGIC):pos] != MAGIC:
                    raise McapError("no MCAP magic after the footer")
                break
            else:
                rec = (Channel if op == _CHANNEL else Schema).read(_stream(body))
                _guarded(register, rec)
    except _CallbackError as failed:
        raise failed.__cause__ from None
    except (McapError, EOFError, struct.error, ValueError):
        damage.truncated, damage.truncated_at_byte = True, pos
    _reconcile(damage, listed, chunk_offsets, targets, channels)
    counts: dict[str, int] = {}
    for _, delivered, topic, _, _ in targets:
        if delivered:
            counts[topic] = counts.get(topic, 0) + delivered
    return ScanResult(schemas, channels, metadata, damage, counts)


def _reconcile(damage: Damage, listed: dict, chunk_offsets: set[int], targets: list[list],
               channels: dict[int, Channel]) -> None:
    """What the summary lists against what the scan read (see the module docstring)."""
    reported = {(c["start_ns"], c["end_ns"]) for c in damage.corrupt_chunks}
    for i, entry in enumerate(sorted(listed["index"], key=lambda c: c.chunk_start_offset)):
        if entry.chunk_start_offset in chunk_offsets:
            continue
        if (entry.message_start_time, entry.message_end_time) not in reported:
            damage.corrupt_chunks.append({
                "chunk": i + 1, "start_ns": entry.message_start_time,
                "end_ns": entry.message_end_time,
                "reason": f"the summary's chunk index lists a chunk at byte "
                          f"{entry.chunk_start_offset} that is not a readable chunk record"})
    read: dict[int, int] = {}
    for target in targets:
        read[target[4]] = read.get(target[4], 0) + target[3]
    damage.messages_read = sum(read.values())
    stats = listed.get("statistics")
    if stats is None:
        return
    damage.messages_listed = stats.message_count
    if not stats.channel_message_counts:  # a writer may leave the per-channel counts out
        if stats.message_count != damage.messages_read:
            damage.count_mismatch["all topics"] = {"listed": stats.message_count,
                                                   "read": damage.messages_read}
        return
    for channel_id in sorted(set(stats.channel_message_counts) | set(read)):
        want, got = stats.channel_message_counts.get(channel_id, 0), read.get(channel_id, 0)
        if want != got:
            topic = channels[channel_id].topic if channel_id in channels else \
                f"channel {channel_id}"
            damage.count_mismatch[topic] = {"listed": want, "read": got}
