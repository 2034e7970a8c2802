"""``hapticguide play``: publish a recording's ROS 2 messages over DDS, like ``ros2 bag play``.

Every CDR channel of the MCAP (or those named) gets a writer with the type and ``ros2msg``
schema the file stores, and each message is written, bytes unchanged, at its log time
relative to the first, divided by ``rate``. The DDS source timestamp of each sample is its
log time: the recording's clock travels with the samples as the header stamps do, so a
reader that times unstamped messages (``Twist``) by their source timestamp sees the times
the sync stage reads from the file. Before the first message the writers wait (up
to ``wait_s``) for readers to match, since volatile DDS topics do not keep samples for
readers that join later; after the last they wait for every sample to be acknowledged, so
a reliable reader has all of them when play returns.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader

from hapticguide.serving.dds import Bus


class PlayError(ValueError):
    """A recording that cannot be played; names the file."""


def run_play(path: Path, rate: float = 1.0, *, topics: list[str] | None = None,
             wait_s: float = 5.0, domain_id: int = 0, bus: Bus | None = None,
             written: dict[tuple[str, int], int] | None = None) -> dict[str, Any]:
    """Play ``path`` at ``rate`` times real time; returns what was published.

    ``topics``: only these (default: every CDR channel); channels in another encoding are
    skipped and listed. ``written``: filled with ``time.monotonic_ns()`` just before each
    write, keyed by topic and log time (the latency benchmark's start of a sample).
    """
    if not rate > 0:
        raise PlayError(f"{path}: the rate must be positive, got {rate}")
    bus = bus or Bus(domain_id)
    try:
        with Path(path).open("rb") as fh:
            summary = make_reader(fh).get_summary()
    except (OSError, McapError, ValueError) as err:
        raise PlayError(f"{path}: cannot read the recording: {err}") from None
    if summary is None:
        raise PlayError(f"{path}: no summary section (a truncated recording: repair it first)")
    chosen = {c.id: c for c in summary.channels.values()
              if topics is None or c.topic in topics}
    missing = sorted(set(topics or ()) - {c.topic for c in chosen.values()})
    if missing:
        raise PlayError(f"{path}: no channel for {missing}; channels: "
                        f"{sorted(c.topic for c in summary.channels.values())}")
    skipped = sorted(c.topic for c in chosen.values() if c.message_encoding != "cdr"
                     or summary.schemas[c.schema_id].encoding != "ros2msg")
    writers = {}
    for cid, c in chosen.items():
        if c.topic not in skipped:
            schema = summary.schemas[c.schema_id]
            writers[cid] = bus.writer(c.topic, schema.name, schema.data.decode())
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and not all(w.matched for w in writers.values()):
        time.sleep(0.01)
    matched = sorted(w.topic for w in writers.values() if w.matched)
    counts: Counter[str] = Counter()
    start, first, behind = time.monotonic(), None, 0.0
    with Path(path).open("rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            writer = writers.get(channel.id)
            if writer is None:
                continue
            first = message.log_time if first is None else first
            due = start + (message.log_time - first) / 1e9 / rate
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            else:
                behind = max(behind, now - due)
            if written is not None:
                written[writer.topic, message.log_time] = time.monotonic_ns()
            writer.write(message.data, message.log_time)
            counts[writer.topic] += 1
    acked = all(w.wait_for_acks(10.0) for w in writers.values())
    return {"recording": str(path), "rate": rate, "published": dict(counts),
            "matched": matched, "skipped": skipped, "acknowledged": acked,
            "seconds": round(time.monotonic() - start, 3), "max_behind_s": round(behind, 4)}
