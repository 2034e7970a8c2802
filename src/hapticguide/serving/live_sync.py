"""Messages as they arrive -> 4 Hz :class:`~hapticguide.serving.predictor.Tick` objects, live.

The sync stage resamples a whole recording at once; a robot has to do it message by
message. :class:`LiveSync` keeps a short buffer per stream and, as soon as a tick can no
longer change, computes it with the sync stage's own resampling functions
(:mod:`hapticguide.data.ingest.resample`) and wheel-speed conversion, so a recording fed through
it message by message, then :meth:`LiveSync.finish`, gives the same ticks as
``hapticguide sync`` (tested).

Samples are given already decoded, in the units of the synced table: poses ``(x, y, yaw)``,
the command ``(v, omega)``, a vector modality its features (haptic ``(r_x, r_y)``), depth a
frame at the VAE's input size. The streams are the required ones and every modality of
:mod:`hapticguide.registry`: vector streams are interpolated linearly (haptic), the frame
stream (depth) gives the newest frame at or before the tick.

When is tick ``T`` final? When every required stream (robot pose, human pose, command)
and each vector stream (haptic), if the topic map names it, have a sample at or after
``T``, and the depth stream, if named, can no longer deliver a frame stamped at or before
``T``. A tick uses the newest frame stamped at or before it (never a later one), so depth
waits for no later frame: it is settled once the newest frame is within three quarters of
the camera's frame period before ``T`` (the next frame, a period later, is stamped after
``T``), or once a frame stamped after ``T`` has arrived. A triggered camera (one frame per tick,
stamped just before it) is settled by the tick's own frame. A stream that stalls
does not block the others for long: once the poses are ``max_gap`` past ``T``, the tick is
computed with what is there (the missing stream is then invalid or absent by the same
rules as in sync: no interpolation across a gap, a command older than ``max_gap`` no longer
holds). A tick whose required streams are invalid is not emitted, which the
:class:`Predictor` sees as a gap.

Bad samples, counted in :attr:`LiveSync.dropped` by reason: non-finite values, a stamp
already seen (duplicate), a sample older than the last emitted tick (too late to use). A
stamp more than ``max_gap`` before the stream's newest one is a clock jump: all buffers
start again (:attr:`LiveSync.clock_jumps`), as sync splits the session there.

Cost: a tick is computed from the samples around it only (:meth:`LiveSync._around`), not
from the whole buffer of about a second per stream, and buffers are searched with
:mod:`bisect`, not NumPy (which would copy the list into an array first): the node
computes a tick in the time between a tick's last sample and its prediction.
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right
from collections import Counter

import numpy as np

from hapticguide import registry
from hapticguide.config import IngestParams
from hapticguide.data.ingest import resample
from hapticguide.data.ingest.streams import POSES, REQUIRED, stream_names
from hapticguide.data.ingest.sync import wheel_speeds
from hapticguide.serving.ticks import Tick


class LiveSync:
    """Per-stream buffers and the tick clock of one live session (module docstring)."""

    def __init__(self, ingest: IngestParams):
        self.p = ingest
        self.tick_ns = round(1e9 / ingest.tick_hz)
        self.gap_ns = round(ingest.max_gap_s * 1e9)
        self.tol_ns = round(ingest.depth_tolerance_s * 1e9)
        self.streams = stream_names()  # the required ones, then each declared modality's
        mapped = {s for s, topic in ingest.topics.model_dump().items() if topic is not None}
        self._declared = registry.vector_modalities()  # a tick's vectors: each, or None
        #: the vector modalities the topic map names (interpolated onto the ticks)
        self.vectors = tuple(m for m in self._declared if m.key in mapped)
        frames = registry.frame_modality()
        #: the frame modality (depth), if the topic map names it
        self.frames = frames if frames is not None and frames.key in mapped else None
        #: the value width of each stream but the frames (whose values are not checked)
        self._width = {**{s: 3 for s in POSES}, "robot_cmd": 2,
                       **{m.key: len(m.features) for m in self._declared}}
        self.dropped: Counter[str] = Counter()
        self.clock_jumps = 0
        self._restart()

    def _restart(self) -> None:
        self._t: dict[str, list[int]] = {s: [] for s in self.streams}
        self._v: dict[str, list[np.ndarray]] = {s: [] for s in self.streams}
        self._next: int | None = None  # the next tick to emit

    def add(self, stream: str, t_ns: int, value: np.ndarray) -> list[Tick]:
        """Add one sample of ``stream``; returns the ticks that became final (oldest first)."""
        if stream not in self.streams:
            raise ValueError(f"unknown stream {stream!r}; streams: {self.streams}")
        value = np.asarray(value)
        if stream in self._width and not np.isfinite(value).all():
            self.dropped["non-finite"] += 1
            return []
        ts = self._t[stream]
        if ts and t_ns < ts[-1] - self.gap_ns:
            self.clock_jumps += 1
            self._restart()
            ts = self._t[stream]
        if self._next is not None and t_ns < self._next - self.tick_ns - self.gap_ns:
            self.dropped["too late"] += 1
            return []
        i = bisect_left(ts, t_ns)
        if i < len(ts) and ts[i] == t_ns:
            self.dropped["duplicate"] += 1
            return []
        ts.insert(i, t_ns)
        self._v[stream].insert(i, value)
        return self._emit()

    def finish(self) -> list[Tick]:
        """The ticks still pending when the stream ends, up to the last pose sample.

        They are computed with what has arrived, as the sync stage ends a recording.
        """
        out: list[Tick] = []
        if self._next is None:
            return out
        end = min(self._t[s][-1] for s in POSES)
        while self._next <= end:
            tick = self._compute(self._next)
            if tick is not None:
                out.append(tick)
            self._next += self.tick_ns
        return out

    def _emit(self) -> list[Tick]:
        if any(not self._t[s] for s in REQUIRED):
            return []
        if self._next is None:  # the grid starts once every required stream has begun
            start = max(self._t[s][0] for s in REQUIRED)
            self._next = -(-start // self.tick_ns) * self.tick_ns
        out = []
        while self._final(self._next):
            tick = self._compute(self._next)
            if tick is not None:
                out.append(tick)
            self._next += self.tick_ns
            self._prune(self._next - self.tick_ns - self.gap_ns - self.tol_ns)
        return out

    def _final(self, t: int) -> bool:
        newest = {s: (self._t[s][-1] if self._t[s] else None) for s in self.streams}
        if any(newest[s] is None or newest[s] < t for s in POSES):
            return False
        if min(newest[s] for s in POSES) >= t + self.gap_ns:
            return True  # poses are far past the tick: do not wait for a stalled stream
        streams = ("robot_cmd", *(m.key for m in self.vectors))
        if any(newest[s] is None or newest[s] < t for s in streams):
            return False
        return self.frames is None or self._frames_settled(t)

    def _frames_settled(self, t: int) -> bool:
        """No frame stamped at or before ``t`` is still to come (module docstring)."""
        ts = self._t[self.frames.key]
        if not ts:
            return False
        if ts[-1] > t:
            return True
        return len(ts) >= 2 and ts[-1] + 0.75 * (ts[-1] - ts[-2]) > t

    def _around(self, s: str, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Stamps and values of a pose, command or vector buffer around tick ``t``: the
        last sample at or before it and the one after (frames: see _compute).

        The resampling functions read no other sample (the bracket of an interpolation,
        the last sample of a hold), and the slice keeps what they test at the ends (a tick
        before the first sample, or at or after the last): they return what the whole
        buffer would give."""
        ts = self._t[s]
        j = bisect_right(ts, t) - 1
        lo, hi = max(j, 0), min(j + 2, len(ts))
        values = self._v[s][lo:hi]
        return (np.asarray(ts[lo:hi], np.int64),
                np.stack(values).astype(np.float64) if values
                else np.zeros((0, self._width[s])))

    def _compute(self, t: int) -> Tick | None:
        at = np.array([t], np.int64)
        robot, ok_r = resample.interp_pose(*self._around("robot_pose", t), at, self.gap_ns)
        human, ok_h = resample.interp_pose(*self._around("human_pose", t), at, self.gap_ns)
        cmd, ok_c = resample.hold(*self._around("robot_cmd", t), at, self.gap_ns)
        if not (ok_r[0] and ok_h[0] and ok_c[0]):
            return None
        vectors: dict[str, np.ndarray | None] = {m.letter: None for m in self._declared}
        for m in self.vectors:
            v, ok = resample.interp_linear(*self._around(m.key, t), at, self.gap_ns)
            vectors[m.letter] = v[0] if ok[0] else None
        frame = None
        if self.frames is not None:
            # the newest frame at or before the tick, by stamp alone (frames are not stacked)
            key = self.frames.key
            j, ok = resample.latest(np.asarray(self._t[key], np.int64), at, self.tol_ns)
            frame = self._v[key][j[0]] if ok[0] else None
        wheels = wheel_speeds(cmd, self.p.wheel_base_m)[0]
        return Tick(t, robot[0], human[0], wheels, vectors, frame)

    def _prune(self, before: int) -> None:
        """Drop samples no later tick can use (keep one before ``before`` for hold/bracket)."""
        for s in self.streams:
            ts = self._t[s]
            k = max(bisect_left(ts, before) - 1, 0)
            if k:
                del ts[:k]
                del self._v[s][:k]
