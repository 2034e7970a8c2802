"""Messages as they arrive -> 4 Hz :class:`~hapticguide.serving.predictor.Tick` objects, live.

The sync stage resamples a whole recording at once; a robot has to do it message by
message. :class:`LiveSync` keeps a short buffer per stream and, as soon as a tick can no
longer change, computes it with the sync stage's own resampling functions
(:mod:`hapticguide.data.ingest.resample`) and wheel-speed conversion, so a recording fed through
it message by message, then :meth:`LiveSync.finish`, gives the same ticks as
``hapticguide sync`` (tested).

Samples are given already decoded, in the units of the synced table: poses ``(x, y, yaw)``,
the command ``(v, omega)``, haptic ``(r_x, r_y)``, depth a frame at the VAE's input size.

When is tick ``T`` final? When every required stream (robot pose, human pose, command)
and the haptic stream, if the topic map names it, have a sample at or after ``T``, and the
depth stream, if named, can no longer deliver a frame stamped at or before ``T``. A tick
uses the newest frame stamped at or before it (never a later one), so depth waits for no
later frame: it is settled once the newest frame is within three quarters of the camera's
frame period before ``T`` (the next frame, a period later, is stamped after ``T``), or
once a frame stamped after ``T`` has arrived. A triggered camera (one frame per tick,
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
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from hapticguide.config import IngestParams
from hapticguide.data.ingest import resample
from hapticguide.data.ingest.streams import REQUIRED
from hapticguide.data.ingest.sync import wheel_speeds
from hapticguide.serving.ticks import Tick

STREAMS = (*REQUIRED, "haptic", "depth")
_POSES = ("robot_pose", "human_pose")


class LiveSync:
    """Per-stream buffers and the tick clock of one live session (module docstring)."""

    def __init__(self, ingest: IngestParams):
        self.p = ingest
        self.tick_ns = round(1e9 / ingest.tick_hz)
        self.gap_ns = round(ingest.max_gap_s * 1e9)
        self.tol_ns = round(ingest.depth_tolerance_s * 1e9)
        self.optional = tuple(s for s in ("haptic", "depth")
                              if getattr(ingest.topics, s) is not None)
        self.dropped: Counter[str] = Counter()
        self.clock_jumps = 0
        self._restart()

    def _restart(self) -> None:
        self._t: dict[str, list[int]] = {s: [] for s in STREAMS}
        self._v: dict[str, list[np.ndarray]] = {s: [] for s in STREAMS}
        self._next: int | None = None  # the next tick to emit

    def add(self, stream: str, t_ns: int, value: np.ndarray) -> list[Tick]:
        """Add one sample of ``stream``; returns the ticks that became final (oldest first)."""
        if stream not in STREAMS:
            raise ValueError(f"unknown stream {stream!r}; streams: {STREAMS}")
        value = np.asarray(value)
        if stream != "depth" and not np.isfinite(value).all():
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
        i = int(np.searchsorted(ts, t_ns))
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
        end = min(self._t[s][-1] for s in _POSES)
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
        newest = {s: (self._t[s][-1] if self._t[s] else None) for s in STREAMS}
        if any(newest[s] is None or newest[s] < t for s in _POSES):
            return False
        if min(newest[s] for s in _POSES) >= t + self.gap_ns:
            return True  # poses are far past the tick: do not wait for a stalled stream
        streams = ("robot_cmd", *(s for s in self.optional if s != "depth"))
        if any(newest[s] is None or newest[s] < t for s in streams):
            return False
        return "depth" not in self.optional or self._depth_settled(t)

    def _depth_settled(self, t: int) -> bool:
        """No frame stamped at or before ``t`` is still to come (module docstring)."""
        ts = self._t["depth"]
        if not ts:
            return False
        if ts[-1] > t:
            return True
        return len(ts) >= 2 and ts[-1] + 0.75 * (ts[-1] - ts[-2]) > t

    def _arrays(self, s: str) -> tuple[np.ndarray, np.ndarray]:
        """Stamps and values of a pose, command or haptic buffer (depth: see _compute)."""
        t = np.asarray(self._t[s], np.int64)
        width = 3 if s in _POSES else 2
        return t, (np.stack(self._v[s]).astype(np.float64) if self._v[s]
                   else np.zeros((0, width)))

    def _compute(self, t: int) -> Tick | None:
        at = np.array([t], np.int64)
        robot, ok_r = resample.interp_pose(*self._arrays("robot_pose"), at, self.gap_ns)
        human, ok_h = resample.interp_pose(*self._arrays("human_pose"), at, self.gap_ns)
        cmd, ok_c = resample.hold(*self._arrays("robot_cmd"), at, self.gap_ns)
        if not (ok_r[0] and ok_h[0] and ok_c[0]):
            return None
        haptic = depth = None
        if "haptic" in self.optional:
            hap, ok = resample.interp_linear(*self._arrays("haptic"), at, self.gap_ns)
            haptic = hap[0] if ok[0] else None
        if "depth" in self.optional:
            # the newest frame at or before the tick, by stamp alone (frames are not stacked)
            j, ok = resample.latest(np.asarray(self._t["depth"], np.int64), at, self.tol_ns)
            depth = self._v["depth"][j[0]] if ok[0] else None
        wheels = wheel_speeds(cmd, self.p.wheel_base_m)[0]
        return Tick(t, robot[0], human[0], wheels, haptic, depth)

    def _prune(self, before: int) -> None:
        """Drop samples no later tick can use (keep one before ``before`` for hold/bracket)."""
        for s in STREAMS:
            ts = self._t[s]
            k = max(int(np.searchsorted(ts, before)) - 1, 0)
            if k:
                del ts[:k]
                del self._v[s][:k]
