"""Windows: synced sessions cut into the paper's 20-tick samples, with their features.

Input: the synced sessions ``<windows.synced_dir>/<participant>/<session>.parquet``
(:func:`hapticguide.data.schema.synced_schema`). Output: Parquet shards under ``windows.out_dir``
with the schema :data:`WINDOW_SCHEMA` (one row per window) plus ``manifest.json``.

Features at tick ``t`` (paper §III-B), all in physical SI units:

- robot ``R = (v_l, v_r, dx_R, dy_R, dth_R)``: wheel speeds (m/s) and the robot pose at ``t``
  expressed in the robot frame at ``t - 1`` (m, m, rad; ``relative_pose(robot[t-1], robot[t])``);
- human ``P = (x_H/R, y_H/R, th_H/R)``: the human pose in the robot frame at ``t``
  (``relative_pose(robot[t], human[t])``);
- haptic ``H = (r_x, r_y)``: end-effector position in the device frame (m);
- depth: only the *reference* ``depth_t_ns`` (stamp of the frame the tick uses) is stored.
  The latent ``D`` depends on the fold's VAE, so the training stage looks it up by
  ``(participant, session, t_ns)`` of the tick in ``data/latents/<protocol>-<fold>.parquet``.

Windows are ``obs_steps + pred_steps`` (20) consecutive ticks of one segment, stride 1.
**Choice:** a window also needs ``robot_history_steps`` (h) ticks of the *same segment*
before its first tick, so a segment of ``L`` ticks yields ``max(0, L - h - 20 + 1)`` windows.
Why: (1) the robot delta ``R`` at the window's first tick needs the tick before it; (2) the
paper's delayed-robot baseline with delay ``n`` needs the robot pose ``n`` ticks before the
last observed tick, which exists on *every* window for ``n <= obs_steps - 1 + h``
(:meth:`WindowArrays.delayed_robot`). Every method (GRU variants and baselines) is therefore
evaluated on exactly the same windows, whatever ``n`` the baseline fits. The cost is
``h`` fewer windows per segment than a plain 20-tick cut. ``robot_world`` keeps those h ticks.

Windows are stored unnormalized: each fold fits its own normalizer on its training
sessions (:mod:`hapticguide.data.normalize`), so one set of shards serves every fold without
leaking test statistics. ``H`` / ``depth_t_ns`` are null for a window in which any *observed*
tick lacks that modality (the model reads H and D on observed ticks only, paper §III-B);
on predicted ticks a missing value is NaN / -1. A variant that needs a modality cannot run
on a window without it, so the training stage evaluates all methods on the same windows.

Shards: one file per participant, ``<participant>.parquet``, or ``<participant>-NNN.parquet``
(NNN = 000, 001, ...) when it has more than ``max_rows_per_shard`` windows. Rows are sorted
by ``(participant, session, start_t_ns)``. Every file is written to a temporary name and
renamed; shards of an earlier run that this run does not write are removed.
``manifest.json`` (written last, deleted first, so its presence means a complete run) holds
the shard list with row counts and the :func:`build_windows` summary.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from hapticguide import registry
from hapticguide.config import Params, WindowParams
from hapticguide.data.features import (
    P_FEATURES,
    R_FEATURES,
    person_features,
    robot_features,
)
from hapticguide.io import atomic_path, atomic_write_json, fixed_list, list_column, remove_stale

if TYPE_CHECKING:
    from hapticguide.data.folds import Fold

FORMAT_VERSION = 1
MANIFEST = "manifest.json"


def _synced_columns() -> list[str]:
    """Columns read from a synced session (the depth frames themselves are not needed)."""
    frames = registry.frame_modality()
    return ["t_ns", "segment", "robot_x", "robot_y", "robot_yaw", "human_x", "human_y",
            "human_yaw", "v_l", "v_r",
            *(c for m in registry.vector_modalities() for c in m.features),
            *([frames.window_column] if frames else [])]


def window_schema(steps: int = 20, history: int = 4,
                  metadata: Mapping[str, str] | None = None) -> pa.Schema:
    """Schema of the window shards for ``steps`` ticks per window and ``history`` robot ticks.

    Fixed-size lists are row-major ``steps x features`` so ``np.reshape(n, steps, k)``
    recovers them (:func:`window_arrays`). Floats are float64: world coordinates and
    the baseline's pose composition then match the synced data bit for bit, and the
    shards stay small (zstd) at the paper's ~56k windows.
    """
    f64, i64 = pa.float64(), pa.int64()
    frames = registry.frame_modality()
    return pa.schema(
        [
            pa.field("participant", pa.string(), nullable=False),
            pa.field("session", pa.string(), nullable=False),
            pa.field("segment", pa.int32(), nullable=False),  # segment id in the synced file
            pa.field("start_t_ns", i64, nullable=False),  # t_ns of the window's first tick
            pa.field("t_ns", pa.list_(i64, steps), nullable=False),  # tick times, ns
            # R per tick: v_l, v_r [m/s], dx_R, dy_R [m], dth_R [rad]   (steps x 5)
            pa.field(registry.BASE, pa.list_(f64, steps * len(R_FEATURES)), nullable=False),
            # P per tick: x_H/R, y_H/R [m], th_H/R [rad]                   (steps x 3)
            pa.field(registry.PERSON, pa.list_(f64, steps * len(P_FEATURES)),
                     nullable=False),
            # per vector modality, its features per tick (the haptic H: r_x, r_y [m]);
            # null if an observed tick lacks it                   (steps x features)
            *(pa.field(m.letter, pa.list_(f64, steps * len(m.features)), nullable=True)
              for m in registry.vector_modalities()),
            # stamp of each tick's depth frame; null if an observed tick lacks one (steps)
            *([pa.field(frames.window_column, pa.list_(i64, steps), nullable=True)]
              if frames else []),
            # robot world x, y, yaw from `history` ticks before the window to its end
            pa.field("robot_world", pa.list_(f64, (history + steps) * 3), nullable=False),
            # human world x, y, yaw over the window                      (steps x 3)
            pa.field("human_world", pa.list_(f64, steps * 3), nullable=False),
        ],
        metadata={k.encode(): str(v).encode() for k, v in (metadata or {}).items()},
    )


#: THE window schema at the paper's settings (8 + 12 ticks, 4 robot history ticks). Shards
#: built with other ``windows`` params have the same columns with other list sizes; their
#: schema-level metadata records ``obs_steps``, ``pred_steps``, ``robot_history_steps``,
#: ``tick_hz``, ``format_version`` and the feature names of R, P, H.
WINDOW_SCHEMA = window_schema(20, 4)


def _window_params(params: Params | WindowParams) -> WindowParams:
    return params.windows if isinstance(params, Params) else params


# --------------------------------------------------------------------------------------
# per-session features and windows
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionWindows:
    """All windows of one synced session as numpy arrays (see :class:`WindowArrays`)."""

    participant: str
    session: str
    tick_hz: float
    segment: np.ndarray  # (n,) int32
    t_ns: np.ndarray  # (n, steps) int64
    R: np.ndarray  # (n, steps, 5)
    P: np.ndarray  # (n, steps, 3)
    vectors: dict[str, np.ndarray]  # letter -> (n, steps, k), NaN where the window lacks it
    present: dict[str, np.ndarray]  # letter -> (n,) bool, every modality (frames too)
    frame_t_ns: np.ndarray  # (n, steps) int64, -1 where the window lacks depth
    robot_world: np.ndarray  # (n, history + steps, 3)
    human_world: np.ndarray  # (n, steps, 3)
    stats: dict[str, Any]  # ticks, segments, longest run, irregular steps, reason


def _meta(schema: pa.Schema) -> dict[str, str]:
    return {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}


def _filled(col: pa.ChunkedArray, fill: float | int) -> tuple[np.ndarray, np.ndarray]:
    """Values with nulls replaced by ``fill`` (exact for int64 ns stamps) and a valid mask."""
    valid = col.is_valid().to_numpy(zero_copy_only=False)
    return pc.fill_null(col, fill).to_numpy(), valid


def _slide(a: np.ndarray, length: int) -> np.ndarray:
    """``(T, ...)`` -> ``(T - length + 1, length, ...)`` views of consecutive rows."""
    v = np.lib.stride_tricks.sliding_window_view(a, length, axis=0)
    return np.moveaxis(v, -1, 1)


def session_windows(table: pa.Table, obs_steps: int, pred_steps: int, history: int,
                    participant: str | None = None,
                    session: str | None = None) -> SessionWindows:
    """Features and windows of one synced session table (vectorised, no per-window loop).

    A window (first tick at row ``s``) is kept when rows ``s - history .. s + steps - 1``
    lie in one *run*: the same ``segment`` and consecutive ``t_ns`` one tick apart. The
    tick check guards against a sync output that breaks its contract; such steps are
    counted in ``stats["irregular_steps"]`` and treated as gaps rather than silently
    producing windows with a time jump inside.
    """
    meta = _meta(table.schema)
    participant = participant or meta.get("participant")
    session = session or meta.get("session")
    if not participant or not session:
        raise ValueError("synced table has no participant/session metadata")
    sid = f"{participant}/{session}"
    if "tick_hz" not in meta:
        raise ValueError(f"{sid}: synced table has no tick_hz metadata")
    tick_hz = float(meta["tick_hz"])
    missing = [c for c in _synced_columns() if c not in table.column_names]
    if missing:
        raise ValueError(f"{sid}: synced table lacks columns {missing}")
    steps = obs_steps + pred_steps
    length = history + steps
    n_rows = table.num_rows

    t_ns = table["t_ns"].to_numpy().astype(np.int64)
    seg = table["segment"].to_numpy().astype(np.int32)
    robot = np.stack([table[c].to_numpy() for c in ("robot_x", "robot_y", "robot_yaw")], -1)
    human = np.stack([table[c].to_numpy() for c in ("human_x", "human_y", "human_yaw")], -1)
    wheels = np.stack([table["v_l"].to_numpy(), table["v_r"].to_numpy()], -1)
    frames = registry.frame_modality()
    # per modality: values at each tick (NaN / -1 where absent) and whether it has one
    tick_values: dict[str, np.ndarray] = {}
    tick_ok: dict[str, np.ndarray] = {}
    for m in registry.vector_modalities():
        cols = [_filled(table[c], 0.0) for c in m.features]
        tick_ok[m.letter] = np.logical_and.reduce([ok for _, ok in cols])
        tick_values[m.letter] = np.where(tick_ok[m.letter][:, None],
                                         np.stack([v for v, _ in cols], -1), np.nan)
    if frames is not None:
        tick_values[frames.letter], tick_ok[frames.letter] = _filled(
            table[frames.window_column], -1)
    for name, a in (("robot pose", robot), ("human pose", human), ("v_l/v_r", wheels)):
        if not np.isfinite(a).all():
            raise ValueError(f"{sid}: non-finite {name} values in the synced session")
    if n_rows > 1 and not (np.diff(t_ns) > 0).all():
        raise ValueError(f"{sid}: t_ns is not strictly increasing")

    # runs: break where the segment changes or the step is not one tick
    period = 1e9 / tick_hz
    dt = np.diff(t_ns)
    irregular = (np.abs(dt - period) > 0.01 * period) & (np.diff(seg) == 0)
    breaks = (np.diff(seg) != 0) | irregular
    run = np.concatenate([[0], np.cumsum(breaks)]) if n_rows else np.zeros(0, np.int64)
    run_len = np.bincount(run) if n_rows else np.zeros(0, np.int64)

    # per-tick features; the robot delta of a run's first tick is undefined (NaN) and is
    # never inside a window because every window has >= 1 history tick of its run
    r_feat, p_feat = robot_features(robot, wheels), person_features(robot, human)
    r_feat[1:, 2:][breaks] = np.nan

    stats: dict[str, Any] = {
        "ticks": int(n_rows),
        "segments": int(np.unique(seg).size),
        "longest_run": int(run_len.max()) if n_rows else 0,
        "irregular_steps": int(irregular.sum()),
        **{f"ticks_with_{m.key}": int(tick_ok[m.letter].sum())
           for m in registry.modalities()},
    }
    if n_rows >= length:
        starts = np.flatnonzero(_slide(run, length)[:, 0] == run[length - 1:])
    else:
        starts = np.zeros(0, np.int64)

    def cut(a: np.ndarray, lo: int) -> np.ndarray:
        """Rows ``lo .. length - 1`` of every kept window, copied out of the view."""
        if n_rows < length:
            return np.zeros((0, length - lo, *a.shape[1:]), a.dtype)
        return np.ascontiguousarray(_slide(a, length)[starts][:, lo:])

    # modalities feed the model on observed ticks only (paper §III-B): only those must exist
    present, values = {}, {}
    for m in registry.modalities():
        present[m.letter] = cut(tick_ok[m.letter], history)[:, :obs_steps].all(axis=1)
        values[m.letter] = cut(tick_values[m.letter], history)
        values[m.letter][~present[m.letter]] = -1 if m.frames else np.nan
    n = int(starts.size)
    stats["windows"] = n
    for m in registry.modalities():
        stats[f"windows_with_{m.key}"] = int(present[m.letter].sum())
    if n == 0:
        stats["reason"] = (
            "no rows" if n_rows == 0 else
            f"no run of {length} consecutive ticks of one segment (robot_history_steps "
            f"{history} + obs_steps {obs_steps} + pred_steps {pred_steps}); longest run: "
            f"{stats['longest_run']} ticks"
        )
    return SessionWindows(
        participant=participant, session=session, tick_hz=tick_hz,
        segment=cut(seg, history)[:, 0] if n else np.zeros(0, np.int32),
        t_ns=cut(t_ns, history), R=cut(r_feat, history), P=cut(p_feat, history),
        vectors={m.letter: values[m.letter] for m in registry.vector_modalities()},
        present=present, frame_t_ns=_frame_stamps(values, frames, n, obs_steps + pred_steps),
        robot_world=cut(robot, 0), human_world=cut(human, history), stats=stats,
    )


def _frame_stamps(values: Mapping[str, np.ndarray], frames: registry.Modality | None,
                  n: int, steps: int) -> np.ndarray:
    """Each window tick's frame stamp (-1 where none, or when no frame stream is declared)."""
    return values[frames.letter] if frames else np.full((n, steps), -1, np.int64)


# --------------------------------------------------------------------------------------
# Arrow <-> numpy
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WindowArrays:
    """Windows as numpy arrays: what training, baselines and metrics consume.

    ``n`` windows, ``steps = obs_steps + pred_steps`` ticks each, ``history`` robot ticks
    before each window. Missing modalities are NaN (H) / -1 (depth stamps) with a mask.
    """

    participant: np.ndarray  # (n,) str
    session: np.ndarray  # (n,) str
    segment: np.ndarray  # (n,) int32
    start_t_ns: np.ndarray  # (n,) int64
    t_ns: np.ndarray  # (n, steps) int64
    R: np.ndarray  # (n, steps, 5)   v_l, v_r, dx_R, dy_R, dth_R
    P: np.ndarray  # (n, steps, 3)   x_H/R, y_H/R, th_H/R
    #: vector modality letter -> (n, steps, k) features (H: r_x, r_y); NaN rows where the
    #: window lacks it
    vectors: dict[str, np.ndarray]
    #: modality letter -> (n,) bool: every observed tick has it (frames included)
    present: dict[str, np.ndarray]
    frame_t_ns: np.ndarray  # (n, steps) int64 depth frame stamps; -1 rows where absent
    robot_world: np.ndarray  # (n, history + steps, 3) world x, y, yaw
    human_world: np.ndarray  # (n, steps, 3) world x, y, yaw
    obs_steps: int
    pred_steps: int
    history: int

    def __len__(self) -> int:
        return int(self.segment.shape[0])

    @property
    def steps(self) -> int:
        return self.obs_steps + self.pred_steps

    @property
    def session_id(self) -> np.ndarray:
        """``"participant/session"`` per window: the ids used by ``folds.json``."""
        return np.char.add(np.char.add(self.participant.astype(str), "/"),
                           self.session.astype(str))

    @property
    def robot_window(self) -> np.ndarray:
        """Robot world poses over the window's own ticks ``(n, steps, 3)``."""
        return self.robot_world[:, self.history:]

    def features(self) -> dict[str, np.ndarray]:
        """R, P and each vector modality: the groups a :class:`MinMaxNormalizer` is fitted on.

        Modalities are taken on the observed ticks only: that is where the model reads
        them, and a predicted tick may lack one (NaN) without making the window unusable.
        """
        return {registry.BASE: self.R, registry.PERSON: self.P,
                **{k: v[:, : self.obs_steps] for k, v in self.vectors.items()}}

    def select(self, mask: np.ndarray) -> WindowArrays:
        """The windows where ``mask`` (bool ``(n,)`` or an index array) selects."""
        per_window = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                per_window[f.name] = value[mask]
            elif isinstance(value, dict):
                per_window[f.name] = {k: v[mask] for k, v in value.items()}
        return replace(self, **per_window)

    def in_sessions(self, sessions: Iterable[str]) -> np.ndarray:
        """Bool mask of the windows whose ``participant/session`` is in ``sessions``."""
        return np.isin(self.session_id, np.asarray(sorted(set(sessions)), dtype=str))

    def delayed_robot(self, n: int) -> np.ndarray:
        """Input of :func:`hapticguide.evaluation.baselines.delayed_robot_predict` for delay ``n``.

        Robot world poses from ``n`` ticks before the last observed tick to ``n`` ticks
        before the last predicted tick: ``(windows, pred_steps + 1, 3)``. Defined on every
        window for ``0 <= n <= obs_steps - 1 + history`` (module docstring).
        """
        hi = self.obs_steps - 1 + self.history
        if not 0 <= n <= hi:
            raise ValueError(f"delay n={n} needs robot poses before the stored history; "
                             f"windows support 0 <= n <= obs_steps - 1 + "
                             f"robot_history_steps = {hi}")
        first = self.history + self.obs_steps - 1 - n
        return self.robot_world[:, first: first + self.pred_steps + 1]


def window_arrays(table: pa.Table) -> WindowArrays:
    """Turn a window table (a shard, or :func:`load_windows`) back into numpy arrays."""
    meta = _meta(table.schema)
    steps = table.schema.field("t_ns").type.list_size
    history = table.schema.field("robot_world").type.list_size // 3 - steps
    if "obs_steps" in meta:
        obs, pred = int(meta["obs_steps"]), int(meta["pred_steps"])
        if obs + pred != steps or int(meta["robot_history_steps"]) != history:
            raise ValueError(f"window metadata {meta} disagrees with list sizes "
                             f"(steps {steps}, history {history})")
    else:
        raise ValueError("window table has no obs_steps/pred_steps metadata; load it with "
                         "load_windows or keep the shard's schema metadata")
    t_ns, _ = list_column(table, "t_ns", (steps,), fill=-1)
    R, _ = list_column(table, registry.BASE, (steps, len(R_FEATURES)))
    P, _ = list_column(table, registry.PERSON, (steps, len(P_FEATURES)))
    vectors, present = {}, {}
    for m in registry.vector_modalities():
        vectors[m.letter], present[m.letter] = list_column(table, m.letter,
                                                           (steps, len(m.features)))
    frames = registry.frame_modality()
    if frames is not None:
        depth, present[frames.letter] = list_column(table, frames.window_column, (steps,),
                                                    fill=-1)
    else:
        depth = np.full((table.num_rows, steps), -1, np.int64)
    robot, _ = list_column(table, "robot_world", (history + steps, 3))
    human, _ = list_column(table, "human_world", (steps, 3))
    return WindowArrays(
        participant=np.asarray(table["participant"].to_pylist(), dtype=str),
        session=np.asarray(table["session"].to_pylist(), dtype=str),
        segment=table["segment"].to_numpy().astype(np.int32),
        start_t_ns=table["start_t_ns"].to_numpy().astype(np.int64),
        t_ns=t_ns.astype(np.int64), R=R, P=P, vectors=vectors, present=present,
        frame_t_ns=depth.astype(np.int64), robot_world=robot, human_world=human,
        obs_steps=obs, pred_steps=pred, history=history,
    )


def windows_table(parts: Sequence[SessionWindows], obs_steps: int, pred_steps: int,
                  history: int, tick_hz: float) -> pa.Table:
    """One Arrow table of the given sessions' windows, sorted by (participant, session, t)."""
    steps = obs_steps + pred_steps
    meta = {
        "format_version": FORMAT_VERSION, "obs_steps": obs_steps, "pred_steps": pred_steps,
        "robot_history_steps": history, "tick_hz": tick_hz,
        f"{registry.BASE}_features": ",".join(R_FEATURES),
        f"{registry.PERSON}_features": ",".join(P_FEATURES),
        **{f"{m.letter}_features": ",".join(m.features) for m in registry.vector_modalities()},
    }
    schema = window_schema(steps, history, meta)
    parts = sorted((p for p in parts if p.t_ns.shape[0]),
                   key=lambda p: (p.participant, p.session))

    def cat(get: Callable[[SessionWindows], np.ndarray], empty: tuple[int, ...],
            dtype: type) -> np.ndarray:
        arrs = [get(p) for p in parts]
        return np.concatenate(arrs) if arrs else np.zeros((0, *empty), dtype)

    t_ns = cat(lambda p: p.t_ns, (steps,), np.int64)
    order = np.arange(t_ns.shape[0])
    if parts:  # sessions are already sorted; sort each session's windows by start time
        sess_idx = np.repeat(np.arange(len(parts)), [p.t_ns.shape[0] for p in parts])
        order = np.lexsort((t_ns[:, 0], sess_idx))

    def column(get: Callable[[SessionWindows], np.ndarray], width: tuple[int, ...],
               dtype: type, letter: str | None = None) -> pa.Array:
        """A fixed-size list column in row order; null where modality ``letter`` is absent."""
        valid = None if letter is None else cat(lambda p: p.present[letter], (), bool)[order]
        return fixed_list(cat(get, width, dtype)[order], pa.from_numpy_dtype(dtype), valid)

    frames = registry.frame_modality()
    counts = [p.t_ns.shape[0] for p in parts]
    arrays = [
        pa.array(np.repeat([p.participant for p in parts], counts)[order]
                 if parts else [], pa.string()),
        pa.array(np.repeat([p.session for p in parts], counts)[order]
                 if parts else [], pa.string()),
        pa.array(cat(lambda p: p.segment, (), np.int32)[order], pa.int32()),
        pa.array(t_ns[order, 0] if len(order) else np.zeros(0, np.int64), pa.int64()),
        fixed_list(t_ns[order], pa.int64()),
        column(lambda p: p.R, (steps, len(R_FEATURES)), np.float64),
        column(lambda p: p.P, (steps, len(P_FEATURES)), np.float64),
        *(column(lambda p, k=m.letter: p.vectors[k], (steps, len(m.features)), np.float64,
                 m.letter) for m in registry.vector_modalities()),
        *([column(lambda p: p.frame_t_ns, (steps,), np.int64, frames.letter)]
          if frames else []),
        column(lambda p: p.robot_world, (history + steps, 3), np.float64),
        column(lambda p: p.human_world, (steps, 3), np.float64),
    ]
    return pa.Table.from_arrays(arrays, schema=schema)


# --------------------------------------------------------------------------------------
# the stage
# --------------------------------------------------------------------------------------


def synced_files(synced_dir: Path | str) -> list[Path]:
    """The synced sessions ``<participant>/<session>.parquet``, sorted."""
    synced_dir = Path(synced_dir)
    if not synced_dir.is_dir():
        raise FileNotFoundError(f"windows.synced_dir {synced_dir} does not exist "
                                "(run the sync stage first)")
    return sorted(synced_dir.glob("*/*.parquet"))


def shard_names(participant: str, rows: int, max_rows: int) -> list[tuple[str, int, int]]:
    """``(file name, first row, end row)`` of a participant's shards."""
    if rows <= max_rows:
        return [(f"{participant}.parquet", 0, rows)]
    k = math.ceil(rows / max_rows)
    return [(f"{participant}-{i:03d}.parquet", i * max_rows, min(rows, (i + 1) * max_rows))
            for i in range(k)]


def build_windows(params: Params | WindowParams) -> dict[str, Any]:
    """Cut every synced session into windows and write the shards; returns the summary.

    Summary (also stored in ``manifest.json``): window settings, ``tick_hz``, per session
    ``sessions["p/s"] = {ticks, segments, longest_run, irregular_steps, windows,
    windows_with_haptic, windows_with_depth, ...}``, ``no_windows["p/s"] = reason`` for
    sessions that yield none, windows per participant, the shard list and the total.
    """
    wp = _window_params(params)
    files = synced_files(wp.synced_dir)
    if not files:
        raise ValueError(f"no synced sessions (*/*.parquet) under windows.synced_dir "
                         f"{wp.synced_dir}")
    by_participant: dict[str, list[SessionWindows]] = {}
    sessions: dict[str, dict[str, Any]] = {}
    no_windows: dict[str, str] = {}
    tick_rates: dict[float, str] = {}
    for f in files:
        table = pq.read_table(f, columns=_synced_columns())
        meta = _meta(table.schema)  # ids from the file's metadata, else from its path
        sw = session_windows(table, wp.obs_steps, wp.pred_steps, wp.robot_history_steps,
                             participant=meta.get("participant", f.parent.name),
                             session=meta.get("session", f.stem))
        sid = f"{sw.participant}/{sw.session}"
        if sid in sessions:
            raise ValueError(f"{f}: session id {sid} appears twice under {wp.synced_dir}")
        tick_rates.setdefault(sw.tick_hz, sid)
        sessions[sid] = {"file": str(f), **sw.stats}
        if sw.stats["windows"] == 0:
            no_windows[sid] = sw.stats["reason"]
        by_participant.setdefault(sw.participant, []).append(sw)
    if len(tick_rates) > 1:
        raise ValueError(f"synced sessions have different tick_hz {tick_rates}; windows "
                         "of one model must share one time step")
    tick_hz = next(iter(tick_rates))

    out_dir = Path(wp.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / MANIFEST).unlink(missing_ok=True)  # incomplete until the new one is written
    shards: list[dict[str, Any]] = []
    written: set[str] = set()
    per_participant: dict[str, int] = {}
    for participant in sorted(by_participant):
        table = windows_table(by_participant[participant], wp.obs_steps, wp.pred_steps,
                              wp.robot_history_steps, tick_hz)
        per_participant[participant] = table.num_rows
        if table.num_rows == 0:
            continue
        for name, lo, hi in shard_names(participant, table.num_rows, wp.max_rows_per_shard):
            if name in written:
                raise ValueError(f"shard name {name} collides between participants; "
                                 "rename a participant")
            with atomic_path(out_dir / name) as tmp:
                pq.write_table(table.slice(lo, hi - lo), tmp, compression="zstd")
            written.add(name)
            shards.append({"file": name, "participant": participant, "rows": hi - lo})
    remove_stale(out_dir, ["*.parquet", "*.tmp"], {out_dir / name for name in written})
    summary = {
        "format_version": FORMAT_VERSION,
        "obs_steps": wp.obs_steps, "pred_steps": wp.pred_steps,
        "robot_history_steps": wp.robot_history_steps, "tick_hz": tick_hz,
        "total_windows": sum(per_participant.values()),
        "windows_per_participant": per_participant,
        "sessions": sessions,
        "no_windows": no_windows,
        "shards": shards,
    }
    atomic_write_json(summary, out_dir / MANIFEST)
    return summary


def read_manifest(out_dir: Path | str) -> dict[str, Any]:
    """The manifest of a complete windows run (raises if the run did not finish)."""
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path} missing: the windows stage has not completed "
                                "(rerun it)")
    return json.loads(path.read_text())


def sessions_with_windows(summary: Mapping[str, Any]) -> dict[str, list[str]]:
    """``{participant: [session, ...]}`` of the sessions that have at least one window."""
    out: dict[str, list[str]] = {}
    for sid, s in sorted(summary["sessions"].items()):
        if s["windows"] > 0:
            p, sess = sid.split("/", 1)
            out.setdefault(p, []).append(sess)
    return out


def load_windows(out_dir: Path | str, sessions: Iterable[str] | None = None,
                 strict: bool = True) -> pa.Table:
    """All windows (or those of ``sessions``, ids ``"participant/session"``) as one table.

    Reads the shards the manifest lists, checks their row counts (a crashed rerun cannot
    mix two runs silently), and returns rows sorted by ``(participant, session,
    start_t_ns)`` with the shards' schema metadata. With ``strict``, a requested session
    that has no windows raises, since folds only name sessions with windows: a miss means
    folds and shards come from different runs.
    """
    out_dir = Path(out_dir)
    manifest = read_manifest(out_dir)
    wanted = None if sessions is None else sorted(set(sessions))
    wanted_p = None if wanted is None else {s.split("/", 1)[0] for s in wanted}
    tables = []
    for shard in manifest["shards"]:
        if wanted_p is not None and shard["participant"] not in wanted_p:
            continue
        t = pq.read_table(out_dir / shard["file"])
        if t.num_rows != shard["rows"]:
            raise ValueError(f"{out_dir / shard['file']} has {t.num_rows} rows, the manifest "
                             f"says {shard['rows']}: rerun the windows stage")
        if wanted is not None:
            ids = pc.binary_join_element_wise(t["participant"], t["session"], "/")
            t = t.filter(pc.is_in(ids, value_set=pa.array(wanted, pa.string())))
        tables.append(t)
    if wanted is not None and strict:
        known = {sid for sid, s in manifest["sessions"].items() if s["windows"] > 0}
        missing = [s for s in wanted if s not in known]
        if missing:
            raise ValueError(f"sessions without windows in {out_dir}: {missing[:10]}"
                             f"{' ...' if len(missing) > 10 else ''}")
    if not tables:
        steps = manifest["obs_steps"] + manifest["pred_steps"]
        meta = {k: manifest[k] for k in ("format_version", "obs_steps", "pred_steps",
                                         "robot_history_steps", "tick_hz")}
        return window_schema(steps, manifest["robot_history_steps"], meta).empty_table()
    table = pa.concat_tables(tables)
    return table.sort_by([("participant", "ascending"), ("session", "ascending"),
                          ("start_t_ns", "ascending")])


# --- the windows of a fold ---------------------------------------------------------


def fold_windows(wa: WindowArrays, fold: Fold, role: str) -> WindowArrays:
    """The windows of the fold's ``role`` sessions (``"train"``, ``"val"`` or ``"test"``)."""
    return wa.select(wa.in_sessions(fold.sessions(role)))


def evaluation_windows(wa: WindowArrays, fold: Fold) -> np.ndarray:
    """THE evaluation set of a fold as a bool mask over ``wa``, for every method.

    Baselines and GRU variants alike score exactly these windows: the windows of the
    fold's ``test`` sessions that have every modality the data set offers on their
    observed ticks (each declared modality that any window has). A variant
    that reads a modality cannot predict a window without it, and comparing methods on
    different windows would not be an ablation. Windows left out (e.g. around a dropped
    depth frame) are counted in each run's ``test_windows_excluded``.
    """
    mask = wa.in_sessions(fold.test)
    for present in wa.present.values():
        if present.any():
            mask &= present
    return mask


def test_windows(wa: WindowArrays, fold: Fold) -> WindowArrays:
    """The windows of :func:`evaluation_windows` (``wa.select`` of its mask)."""
    return wa.select(evaluation_windows(wa, fold))


test_windows.__test__ = False  # a library function, not a pytest test
