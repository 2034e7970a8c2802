"""``hapticguide inspect FILE.mcap``: what a recording holds and what the topic map sees.

Reads only the record headers and log times (no message decoding), so it is quick on
large files and works on files the sync stage would refuse.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from hapticguide.config import TopicMap
from hapticguide.data.ingest.streams import channel_types, stream_names, supported_types


def channel_timing(path: Path) -> dict[str, np.ndarray]:
    """Topic -> sorted log times (ns) of all its messages."""
    times: dict[str, list[int]] = {}
    with path.open("rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            times.setdefault(channel.topic, []).append(message.log_time)
    return {k: np.sort(np.asarray(v, dtype=np.int64)) for k, v in times.items()}


def inspect_file(path: Path, topics: TopicMap, gap_s: float = 0.5) -> str:
    """Human-readable report of the channels of ``path`` and the topic map's reading."""
    types = channel_types(path)
    timing = channel_timing(path)
    lines = [f"{path}", "", f"{'topic':34} {'type':44} {'msgs':>6} {'rate Hz':>8} "
             f"{'max gap s':>9} {'gaps>' + str(gap_s):>7}"]
    for topic, (msg_type, enc) in sorted(types.items()):
        t = timing.get(topic, np.zeros(0, np.int64))
        dt = np.diff(t) / 1e9
        rate = 1 / np.median(dt) if dt.size else float("nan")
        label = msg_type if enc == "cdr" else f"{msg_type} [{enc}]"
        lines.append(f"{topic:34} {label:44} {t.size:6d} {rate:8.1f} "
                     f"{(dt.max() if dt.size else 0):9.3f} {int((dt > gap_s).sum()):7d}")
    lines += ["", "topic map:"]
    mapping = topics.model_dump()
    for name in stream_names():
        topic = mapping[name]
        if not topic:
            verdict = "not mapped (modality absent)"
        elif topic not in types:
            verdict = "MISSING from file"
        elif types[topic][1] != "cdr":
            verdict = f"UNSUPPORTED encoding {types[topic][1]!r} (need 'cdr')"
        elif types[topic][0] not in supported_types(name):
            verdict = f"UNSUPPORTED type {types[topic][0]} (supported: {supported_types(name)})"
        else:
            verdict = f"ok ({types[topic][0]})"
        lines.append(f"  {name:11} <- {topic or '-':34} {verdict}")
    return "\n".join(lines)

