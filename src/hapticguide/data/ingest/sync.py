"""Synchronization of one raw session onto the 4 Hz tick grid (the ``sync`` stage's work).

Per file: read the mapped streams (:mod:`.streams`), split at clock jumps, resample each
epoch onto ticks at absolute multiples of the tick period (:mod:`.resample`), keep the
ticks where robot pose, human pose and command are all valid, number the contiguous runs
as segments, and write ``<out_dir>/<participant>/<session>.parquet``
(:func:`hapticguide.data.schema.synced_schema`). The stage over a folder, its report and
its error policy are :mod:`hapticguide.pipeline.sync`.
"""

from __future__ import annotations

import itertools
import os
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from hapticguide import registry
from hapticguide.config import IngestParams
from hapticguide.data.ingest import resample
from hapticguide.data.ingest.streams import (
    POSES,
    REQUIRED,
    IngestError,
    SessionStreams,
    Stream,
    is_frames,
    pose_xyyaw,
)
from hapticguide.data.ingest.streams import read_streams as _read
from hapticguide.data.schema import synced_schema


def session_identity(path: Path, raw_dir: Path, meta: dict[str, dict[str, str]]) -> tuple:
    """(participant, session, source): the ``session`` metadata record, else the path."""
    rec = meta.get("session", {})
    rel = path.relative_to(raw_dir) if path.is_relative_to(raw_dir) else Path(path.name)
    participant = rec.get("participant") or (rel.parent.name or "unknown")
    return participant, rec.get("session") or path.stem, rec.get("source", "real")


def clock_epochs(streams: dict[str, Stream], max_gap_ns: int) -> list[int]:
    """File positions where the session clock jumps back by more than ``max_gap``.

    All streams are merged in file order (the order the recorder wrote them); a message
    whose stamp lies more than ``max_gap`` behind the newest stamp of the current epoch
    starts a new epoch. One jump of the session clock is one cut, however many streams
    show it.
    """
    seq = np.concatenate([s.seq for s in streams.values()])
    t = np.concatenate([s.t_ns for s in streams.values()])
    order = np.argsort(seq, kind="stable")
    cuts: list[int] = []
    newest = None
    for q, stamp in zip(seq[order].tolist(), t[order].tolist(), strict=True):
        if newest is not None and stamp < newest - max_gap_ns:
            cuts.append(q)
            newest = stamp
        else:
            newest = stamp if newest is None else max(newest, stamp)
    return cuts


def _epoch(s: Stream, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    """Samples of ``s`` written in file positions [lo, hi), sorted by stamp.

    Depth values (the frames) are not copied: the epoch needs only their stamps, and
    :func:`_global_index` maps matched stamps back to frames of the whole stream.
    """
    idx = np.flatnonzero((s.seq >= lo) & (s.seq < hi))
    idx = idx[np.argsort(s.t_ns[idx], kind="stable")]
    return s.t_ns[idx], (s.values[idx] if not is_frames(s.name) else np.zeros((idx.size, 0)))


def resample_session(ss: SessionStreams, p: IngestParams) -> tuple[dict, dict]:
    """Columns of the synced table and resampling statistics."""
    tick_ns = round(1e9 / p.tick_hz)
    gap_ns = round(p.max_gap_s * 1e9)
    st = ss.streams
    cuts = clock_epochs({k: st[k] for k in REQUIRED}, gap_ns)
    bounds = [0, *cuts, np.iinfo(np.int64).max]
    vectors, frames = registry.vector_modalities(), registry.frame_modality()
    cols: dict[str, list] = {k: [] for k in (
        "t_ns", "segment", "robot", "human", "cmd",
        *(f"{m.key}{x}" for m in vectors for x in ("", "_ok")),
        *((f"{frames.key}_idx", f"{frames.key}_ok") if frames else ()))}
    grid_ticks, seg_offset = 0, 0
    lost: list[str] = []  # epochs that yield no tick, and why (reported, never silent)
    for epoch, (lo, hi) in enumerate(itertools.pairwise(bounds)):
        parts = {k: _epoch(st[k], lo, hi) for k in st}
        few = {s: int(parts[s][0].size) for s in REQUIRED if parts[s][0].size < 2}
        if few:
            if any(parts[s][0].size for s in REQUIRED):  # not an empty stretch of file
                lost.append(f"epoch {epoch} (from message {lo}): too few samples {few}")
            continue
        start = max(parts[k][0][0] for k in REQUIRED)
        end = min(parts[k][0][-1] for k in POSES)
        ticks = resample.tick_grid(int(start), int(end), tick_ns)
        if ticks.size == 0:
            spans = {s: [round(parts[s][0][0] / 1e9, 3), round(parts[s][0][-1] / 1e9, 3)]
                     for s in REQUIRED}
            lost.append(f"epoch {epoch} (from message {lo}): required streams do not overlap in "
                        f"time (stamps, s: {spans})")
            continue
        grid_ticks += ticks.size
        robot, ok_r = resample.interp_pose(parts["robot_pose"][0], _pose(parts["robot_pose"]),
                                           ticks, gap_ns)
        human, ok_h = resample.interp_pose(parts["human_pose"][0], _pose(parts["human_pose"]),
                                           ticks, gap_ns)
        cmd, ok_c = resample.hold(*parts["robot_cmd"], ticks, gap_ns)
        valid = ok_r & ok_h & ok_c
        seg = resample.segments(valid)
        ticked = {"t_ns": ticks, "segment": seg + seg_offset, "robot": robot, "human": human,
                  "cmd": cmd}
        for m in vectors:  # linear between samples, never across a gap
            ticked[m.key], ticked[f"{m.key}_ok"] = (
                resample.interp_linear(*parts[m.key], ticks, gap_ns) if m.key in parts else
                (np.full((ticks.size, len(m.features)), np.nan), np.zeros(ticks.size, bool)))
        if frames is not None:  # the newest frame at or before the tick
            key = frames.key
            if key in parts:
                didx, ok_d = resample.latest(parts[key][0], ticks,
                                             round(p.depth_tolerance_s * 1e9))
                didx = _global_index(st[key], parts[key][0], didx, ok_d)
            else:
                didx, ok_d = np.full(ticks.size, -1), np.zeros(ticks.size, bool)
            ticked[f"{key}_idx"], ticked[f"{key}_ok"] = didx, ok_d
        for key, arr in ticked.items():
            cols[key].append(arr[valid])
        seg_offset += int(seg.max()) + 1 if valid.any() else 0
    out = {k: (np.concatenate(v) if v else None) for k, v in cols.items()}
    stats = {"clock_jumps": len(cuts), "epoch_cuts": cuts, "grid_ticks": grid_ticks,
             "ticks": 0 if out["t_ns"] is None else int(out["t_ns"].size),
             "segments": seg_offset, "epochs_without_ticks": lost}
    return out, stats


def _pose(part: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    return pose_xyyaw(Stream("", "", "", part[0], part[1], np.zeros(0)))


def _global_index(depth: Stream, epoch_t: np.ndarray, idx: np.ndarray,
                  ok: np.ndarray) -> np.ndarray:
    """Frame indices into the whole depth stream for matched ticks, -1 elsewhere."""
    out = np.full(idx.size, -1, np.int64)
    if ok.any():
        order = np.argsort(depth.t_ns, kind="stable")
        pos = np.searchsorted(depth.t_ns[order], epoch_t[idx[ok]])
        out[ok] = order[pos]
    return out


def _depth_stats(depth: Stream | None, used: np.ndarray | None, cuts: list[int]) -> dict:
    """Frames received and used, and drops estimated from gaps within each clock epoch."""
    if depth is None:
        return {"frames": 0, "used": 0, "dropped_estimate": 0, "ticks_without_frame": 0}
    dropped = 0
    bounds = [0, *cuts, np.iinfo(np.int64).max]
    for lo, hi in itertools.pairwise(bounds):
        dt = np.diff(np.sort(depth.t_ns[(depth.seq >= lo) & (depth.seq < hi)]))
        if dt.size:
            med = np.median(dt)
            dropped += int(np.sum(np.maximum(np.rint(dt / med) - 1, 0)[dt > 1.5 * med]))
    n_used = int(np.unique(used[used >= 0]).size) if used is not None else 0
    without = int(np.sum(used < 0)) if used is not None else 0
    return {"frames": int(depth.t_ns.size), "used": n_used, "dropped_estimate": dropped,
            "ticks_without_frame": without}


def wheel_speeds(cmd: np.ndarray, wheel_base_m: float) -> np.ndarray:
    """``(n, 2)`` v_l, v_r [m/s] of a differential drive from commands ``(n, 2)`` v, omega."""
    v, om = cmd[:, 0], cmd[:, 1]
    half = wheel_base_m / 2
    return np.stack([v - om * half, v + om * half], axis=-1)


def to_table(cols: dict, ss: SessionStreams, p: IngestParams, ident: tuple) -> pa.Table:
    participant, session, source = ident
    w, h = p.depth_size
    wheels = wheel_speeds(cols["cmd"], p.wheel_base_m)
    meta = {"participant": participant, "session": session, "source": source,
            "raw_file": str(ss.path), "tick_hz": p.tick_hz, "depth_width": w, "depth_height": h}
    schema = synced_schema(w, h, meta)
    data = {
        "t_ns": cols["t_ns"], "segment": cols["segment"].astype(np.int32),
        "robot_x": cols["robot"][:, 0], "robot_y": cols["robot"][:, 1],
        "robot_yaw": cols["robot"][:, 2], "human_x": cols["human"][:, 0],
        "human_y": cols["human"][:, 1], "human_yaw": cols["human"][:, 2],
        "v_l": wheels[:, 0], "v_r": wheels[:, 1],
    }
    arrays = [pa.array(data[f.name], f.type) for f in schema if f.name in data]
    for m in registry.vector_modalities():
        ok = cols[f"{m.key}_ok"]
        arrays += [pa.array(cols[m.key][:, i], pa.float64(), mask=~ok)
                   for i in range(len(m.features))]
    frames = registry.frame_modality()
    if frames is not None:
        arrays += _frame_columns(ss.streams.get(frames.key), cols[f"{frames.key}_idx"],
                                 cols[f"{frames.key}_ok"], w * h)
    return pa.Table.from_arrays(arrays, schema=schema)


def _frame_columns(stream: Stream | None, idx: np.ndarray, ok: np.ndarray,
                   size: int) -> list[pa.Array]:
    """The frame stamp and the frame of each tick (null where none is near)."""
    flat = np.zeros((ok.size, size), np.uint16)
    stamps = np.zeros(ok.size, np.int64)
    if stream is not None and ok.any():
        flat[ok] = stream.values[idx[ok]].reshape(-1, size)
        stamps[ok] = stream.t_ns[idx[ok]]
    return [pa.array(stamps, pa.int64(), mask=~ok),
            pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel(), pa.uint16()), size,
                                              mask=pa.array(~ok))]


def sync_file(path: Path, raw_dir: Path, p: IngestParams, finalize: bool = True) -> dict:
    """Sync one file; returns its report entry (and writes its Parquet unless skipped).

    With ``finalize=False`` (the parallel stage) the table stays under a temporary name
    recorded in ``entry["pending"]`` until :func:`claim_outputs` moves it into place.
    An unexpected error is reported as a skipped file (with its type), so one bad file
    never leaves the report without an entry for every input.
    """
    try:
        return _sync_file(path, raw_dir, p, finalize)
    except Exception as err:
        return {"file": str(path), "status": "skipped",
                "reason": f"unexpected {type(err).__name__}: {err}"}


def _sync_file(path: Path, raw_dir: Path, p: IngestParams, finalize: bool) -> dict:
    entry: dict = {"file": str(path)}
    try:
        ss = _read(path, p.topics.model_dump(), p.time_source, tuple(p.depth_size))
    except IngestError as err:
        return {**entry, "status": "skipped", "reason": err.problem}
    ident = session_identity(path, raw_dir, ss.metadata)
    entry.update(participant=ident[0], session=ident[1], source=ident[2],
                 streams={k: s.summary() for k, s in ss.streams.items()},
                 damage=ss.damage.to_dict())
    empty = [k for k in REQUIRED if ss.streams[k].t_ns.size < 2]
    if empty:
        return {**entry, "status": "skipped",
                "reason": f"empty: no usable samples of {empty}"}
    cols, stats = resample_session(ss, p)
    entry.update(stats)
    cuts = entry.pop("epoch_cuts")
    frames = registry.frame_modality()
    if frames is not None:
        entry[frames.key] = _depth_stats(ss.streams.get(frames.key), cols[f"{frames.key}_idx"],
                                         cuts)
    entry["modalities"] = {m.key: m.key in ss.streams for m in registry.modalities()}
    if stats["ticks"] < p.min_ticks:
        return {**entry, "status": "skipped",
                "reason": f"too short: {stats['ticks']} valid ticks < ingest.min_ticks "
                          f"{p.min_ticks}"}
    lost = []
    if ss.damage.damaged:
        lost.append(ss.damage.describe())
    if stats["epochs_without_ticks"]:
        n = len(stats["epochs_without_ticks"])
        lost.append(f"{n} clock epoch(s) yield no ticks (streams on different clocks? "
                    "ingest.time_source: log puts all on the recorder's clock), first: "
                    f"{stats['epochs_without_ticks'][0]}")
    nonfinite = {k: s.nonfinite for k, s in ss.streams.items() if s.nonfinite}
    if nonfinite:
        lost.append(f"non-finite samples dropped: {nonfinite}")
    out = Path(p.out_dir) / ident[0] / f"{ident[1]}.parquet"
    out.parent.mkdir(parents=True, exist_ok=True)
    # a name of its own per input file: the parent moves it into place (see claim_outputs)
    tmp = out.with_name(f".{out.name}.{zlib.crc32(str(path).encode()):08x}.tmp")
    pq.write_table(to_table(cols, ss, p, ident), tmp, compression="zstd", compression_level=1)
    entry["output"], entry["pending"] = str(out), str(tmp)
    if finalize:
        claim_outputs([entry])
    return {**entry, "status": "salvaged" if lost else "ok", "reason": "; ".join(lost)}


def claim_outputs(entries: list[dict]) -> None:
    """Move each written table into place; a second file with the same session is skipped.

    Workers write under per-input temporary names, so two raw files that claim the same
    participant/session never overwrite each other; the first in file order wins.
    """
    claimed: dict[str, str] = {}
    for e in entries:
        tmp = e.pop("pending", None)
        if tmp is None:
            continue
        out = e["output"]
        if out in claimed:
            Path(tmp).unlink(missing_ok=True)
            e.update(status="skipped", output=None,
                     reason=f"same participant/session as {claimed[out]}")
            continue
        os.replace(tmp, out)
        claimed[out] = e["file"]
