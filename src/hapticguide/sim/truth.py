"""The simulator's ground truth of every session, for the model-free calibration stage
and for checking predicted distributions.

The ``simulate`` stage knows what no recording shows: the robot's and the person's true
paths (the torso, and the walking path without the gait's sway) and samples of the
person's true future at a few tick instants (the same session replayed with other person
noise after the tick: :func:`hapticguide.sim.simulate.branch_futures`). It writes them to
one Parquet file (``calibration.truth_file``; ``data/README.md``, "data/sim_truth.parquet"),
one row per session, so the ``calibrate`` and ``report`` stages compute their figures from
the file alone and editing a figure (or a metric it uses) never reruns the simulation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from hapticguide.io import atomic_path

#: columns holding a ``(ticks, 3)`` path, flattened row by row (x, y, yaw per tick)
PATHS = ("robot", "torso", "walk")


@dataclass
class TickSamples:
    """One session's truth sampled on the tick grid (the same instants ``sync`` uses)."""

    robot: np.ndarray  # (T, 3)
    torso: np.ndarray  # (T, 3) torso marker pose
    walk: np.ndarray  # (T, 3) walking path without gait (to isolate sway and yaw wobble)


@dataclass
class Branches:
    """Samples of the person's true future after some tick instants of one session."""

    ticks: list[int]  # the instants: tick index from t = 0 (the last observed tick)
    futures: np.ndarray  # (instants, replicas, horizon ticks, 3) torso pose; replica 0 is
    # the recorded session

    @property
    def spread_m(self) -> np.ndarray:
        """Intrinsic spread per instant: RMS distance of the last future tick's positions
        from their mean."""
        end = self.futures[:, :, -1, :2]
        return np.sqrt(np.mean(np.sum((end - end.mean(1, keepdims=True)) ** 2, -1), 1))


@dataclass
class Walls:
    """How near the walls one session came (:mod:`hapticguide.sim.room`): the clearance of
    the robot's footprint and of the person's body on the tick grid, their minima at the
    physics rate, the person's wall contacts (onsets) and the seconds the robot spent on
    the wall guard's escape turns."""

    robot_clearance: np.ndarray  # (T,) m, at the ticks of TickSamples
    person_clearance: np.ndarray  # (T,) m
    robot_min_m: float
    person_min_m: float
    contacts: int
    guard_s: float


@dataclass
class SessionTruth:
    """What the calibration needs of one simulated session."""

    participant: str
    session: str
    duration_s: float
    start_ns: int  # session clock at t = 0: tick k is stamped start_ns + k / tick_hz
    bytes: int  # size of the session's MCAP file
    hesitations: int  # hesitation onsets
    branches: Branches
    ticks: TickSamples
    walls: Walls


def _schema(metadata: Mapping[str, str]) -> pa.Schema:
    path = pa.list_(pa.float64())
    return pa.schema([("participant", pa.string()), ("session", pa.string()),
                      ("duration_s", pa.float64()), ("start_ns", pa.int64()),
                      ("bytes", pa.int64()), ("hesitations", pa.int64()),
                      ("branch_ticks", pa.list_(pa.int64())), ("futures", path),
                      *((name, path) for name in PATHS),
                      ("robot_clearance", path), ("person_clearance", path),
                      ("robot_min_clearance_m", pa.float64()),
                      ("person_min_clearance_m", pa.float64()),
                      ("wall_contacts", pa.int64()), ("guard_s", pa.float64())],
                     metadata={k.encode(): str(v).encode() for k, v in metadata.items()})


def write_truth(sessions: Sequence[SessionTruth], path: Path | str,
                metadata: Mapping[str, str]) -> Path:
    """Write ``sessions`` (atomically) with ``metadata`` (how the file was made: tick rate,
    spread settings, camera mode) in the schema's metadata."""
    columns = {"participant": [s.participant for s in sessions],
               "session": [s.session for s in sessions],
               "duration_s": [s.duration_s for s in sessions],
               "start_ns": [s.start_ns for s in sessions],
               "bytes": [s.bytes for s in sessions],
               "hesitations": [s.hesitations for s in sessions],
               "branch_ticks": [list(s.branches.ticks) for s in sessions],
               "futures": [s.branches.futures.reshape(-1) for s in sessions],
               **{name: [np.asarray(getattr(s.ticks, name), np.float64).reshape(-1)
                         for s in sessions] for name in PATHS},
               "robot_clearance": [s.walls.robot_clearance for s in sessions],
               "person_clearance": [s.walls.person_clearance for s in sessions],
               "robot_min_clearance_m": [s.walls.robot_min_m for s in sessions],
               "person_min_clearance_m": [s.walls.person_min_m for s in sessions],
               "wall_contacts": [s.walls.contacts for s in sessions],
               "guard_s": [s.walls.guard_s for s in sessions]}
    table = pa.table(columns, schema=_schema(metadata))
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def read_truth(path: Path | str) -> tuple[list[SessionTruth], dict[str, str]]:
    """The sessions and metadata of a file :func:`write_truth` wrote (each branch's
    futures shaped by the metadata's ``spread_replicas`` and ``spread_ticks``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no simulator truth file (run the simulate stage)")
    table = pq.read_table(path)
    missing = [f.name for f in _schema({}) if f.name not in table.column_names]
    if missing:
        raise ValueError(f"{path}: not a simulator truth file (it lacks columns {missing})")
    rows = table.to_pylist()
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    shape = (int(meta["spread_replicas"]), int(meta["spread_ticks"]), 3)
    return [SessionTruth(r["participant"], r["session"], r["duration_s"], r["start_ns"],
                         r["bytes"], r["hesitations"],
                         Branches(list(r["branch_ticks"]),
                                  np.asarray(r["futures"], np.float64).reshape(-1, *shape)),
                         TickSamples(*(np.asarray(r[name], np.float64).reshape(-1, 3)
                                       for name in PATHS)),
                         Walls(np.asarray(r["robot_clearance"], np.float64),
                               np.asarray(r["person_clearance"], np.float64),
                               r["robot_min_clearance_m"], r["person_min_clearance_m"],
                               r["wall_contacts"], r["guard_s"]))
            for r in rows], meta


def futures_by_window(sessions: Sequence[SessionTruth], tick_hz: float) -> dict[
        tuple[str, str, int], np.ndarray]:
    """The future positions ``(replicas, ticks, 2)`` of every branch instant, keyed as a
    prediction window is: (participant, session, stamp of its first predicted tick)."""
    tick_ns = round(1e9 / tick_hz)
    return {(s.participant, s.session, s.start_ns + (k + 1) * tick_ns): f[:, :, :2]
            for s in sessions
            for k, f in zip(s.branches.ticks, s.branches.futures, strict=True)}
