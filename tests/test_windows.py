"""Windows stage: features, window cutting, shards (on hand-made synced sessions)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hapticguide.config import FoldParams, Params, WindowParams
from hapticguide.data.schema import synced_schema
from hapticguide.data.windows import (
    MANIFEST,
    WINDOW_SCHEMA,
    build_windows,
    load_windows,
    session_windows,
    window_arrays,
    windows_table,
)
from hapticguide.evaluation.baselines import delayed_robot_predict
from hapticguide.pipeline.windows import run_windows_stage

TICK_NS = 250_000_000
T0 = 1_700_000_000_000_000_000
OBS, PRED, HIST = 8, 12, 4
STEPS = OBS + PRED
DW, DH = 4, 3


def synced_table(participant: str, session: str, robot: np.ndarray, human: np.ndarray, *,
                 segment: np.ndarray | None = None, t_ns: np.ndarray | None = None,
                 wheels: np.ndarray | None = None, haptic: np.ndarray | None = None,
                 depth_ok: np.ndarray | None = None) -> pa.Table:
    """A synced session with the real schema: ``haptic`` NaN rows / ``depth_ok`` False -> null.

    ``haptic=None`` means a robot without a haptic device (all null).
    """
    n = len(robot)
    segment = np.zeros(n, np.int32) if segment is None else np.asarray(segment, np.int32)
    if t_ns is None:  # one tick apart, plus a 2-tick gap where the segment changes
        steps = np.ones(n, np.int64)
        steps[0] = 0
        steps[1:][np.diff(segment) != 0] = 3
        t_ns = T0 + np.cumsum(steps) * TICK_NS
    wheels = np.full((n, 2), 0.4) if wheels is None else wheels
    haptic = np.full((n, 2), np.nan) if haptic is None else haptic
    h_ok = np.isfinite(haptic).all(axis=1)
    depth_ok = np.ones(n, bool) if depth_ok is None else depth_ok
    meta = {"participant": participant, "session": session, "source": "sim",
            "raw_file": "none", "tick_hz": 4.0, "depth_width": DW, "depth_height": DH}
    schema = synced_schema(DW, DH, meta)
    depth = pa.FixedSizeListArray.from_arrays(
        pa.array(np.ones(n * DW * DH, np.uint16), pa.uint16()), DW * DH, mask=pa.array(~depth_ok))
    cols = [pa.array(t_ns, pa.int64()), pa.array(segment, pa.int32()),
            *(pa.array(robot[:, i], pa.float64()) for i in range(3)),
            *(pa.array(human[:, i], pa.float64()) for i in range(3)),
            pa.array(wheels[:, 0], pa.float64()), pa.array(wheels[:, 1], pa.float64()),
            pa.array(np.nan_to_num(haptic[:, 0]), pa.float64(), mask=~h_ok),
            pa.array(np.nan_to_num(haptic[:, 1]), pa.float64(), mask=~h_ok),
            pa.array(np.where(depth_ok, t_ns - 30_000_000, 0), pa.int64(), mask=~depth_ok),
            depth]
    return pa.Table.from_arrays(cols, schema=schema)


def straight(n: int, heading: float = 0.0, speed: float = 0.4, behind: float = 0.8,
             x0: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Robot driving straight along ``heading``; the person ``behind`` metres behind it."""
    s = x0 + speed / 4.0 * np.arange(n)
    u = np.array([np.cos(heading), np.sin(heading)])
    robot = np.column_stack([s * u[0], s * u[1], np.full(n, heading)])
    human = robot.copy()
    human[:, :2] -= behind * u
    return robot, human


def write_session(root: Path, table: pa.Table) -> Path:
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    path = root / meta["participant"] / f"{meta['session']}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return path


def make_dataset(root: Path, lengths: dict[str, list[int]], seed: int = 0) -> None:
    """Synthetic sessions ``lengths[participant] = [ticks, ...]`` with random smooth motion."""
    rng = np.random.default_rng(seed)
    for p, ls in lengths.items():
        for i, n in enumerate(ls):
            yaw = np.cumsum(rng.normal(0, 0.05, n))
            v = rng.uniform(0.2, 0.5)
            xy = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw)]) * v / 4, axis=0)
            robot = np.column_stack([xy, yaw])
            human = robot + rng.normal(0, 0.05, (n, 3)) - [0.7, 0.0, 0.0]
            hap = rng.normal(0, 0.02, (n, 2))
            write_session(root, synced_table(p, f"s{i:03d}", robot, human, haptic=hap))


def windows_params(root: Path, max_rows: int = 20000) -> WindowParams:
    return WindowParams(obs_steps=OBS, pred_steps=PRED, robot_history_steps=HIST,
                        synced_dir=str(root / "synced"), out_dir=str(root / "windows"),
                        max_rows_per_shard=max_rows)


# --- features ----------------------------------------------------------------------------


@pytest.mark.parametrize("heading", [0.0, 2.5, -1.2])
def test_features_straight_line(heading: float) -> None:
    robot, human = straight(30, heading)
    sw = session_windows(synced_table("p", "s", robot, human), OBS, PRED, HIST)
    assert sw.R.shape == (30 - HIST - STEPS + 1, STEPS, 5)
    np.testing.assert_allclose(sw.P, np.broadcast_to([-0.8, 0.0, 0.0], sw.P.shape), atol=1e-12)
    np.testing.assert_allclose(sw.R, np.broadcast_to([0.4, 0.4, 0.1, 0.0, 0.0], sw.R.shape),
                               atol=1e-12)


def test_features_turn_and_lateral_offset() -> None:
    """Turning robot: dth_R = omega * dt; a person to the robot's left has y_H/R > 0."""
    n, omega = 30, 0.4
    yaw = omega / 4 * np.arange(n)
    robot = np.column_stack([np.zeros(n), np.zeros(n), yaw])  # turning on the spot
    left = np.column_stack([-np.sin(yaw), np.cos(yaw)]) * 0.3  # 0.3 m to its left
    human = np.column_stack([left, yaw + 0.2])
    wheels = np.column_stack([np.full(n, -0.06), np.full(n, 0.06)])
    sw = session_windows(synced_table("p", "s", robot, human, wheels=wheels), OBS, PRED, HIST)
    np.testing.assert_allclose(sw.R[..., 4], omega / 4, atol=1e-12)
    np.testing.assert_allclose(sw.R[..., 2:4], 0.0, atol=1e-12)
    np.testing.assert_allclose(sw.R[..., :2], np.broadcast_to([-0.06, 0.06], sw.R[..., :2].shape))
    np.testing.assert_allclose(sw.P, np.broadcast_to([0.0, 0.3, 0.2], sw.P.shape), atol=1e-12)


# --- window cutting ----------------------------------------------------------------------


@pytest.mark.parametrize("lengths", [[23], [24], [25, 40], [10, 24, 31], [50, 3, 23]])
def test_window_count_per_segment(lengths: list[int]) -> None:
    n = sum(lengths)
    robot, human = straight(n)
    seg = np.repeat(np.arange(len(lengths)), lengths)
    sw = session_windows(synced_table("p", "s", robot, human, segment=seg), OBS, PRED, HIST)
    expect = [max(0, n_seg - HIST - STEPS + 1) for n_seg in lengths]
    assert sw.stats["windows"] == sum(expect) == len(sw.t_ns)
    assert np.bincount(sw.segment, minlength=len(lengths)).tolist() == expect


def test_windows_never_cross_segments_or_gaps() -> None:
    # segments 0 and 1 (a gap between them) and a time jump inside segment 1, which breaks
    # the sync contract and must act as a gap too
    lengths = [40, 60]
    n = sum(lengths)
    robot, human = straight(n)
    seg = np.repeat([0, 1], lengths)
    robot[:, 0] = np.arange(n) * 0.1 + seg * 100.0  # a segment jump shows up in the x deltas
    t = T0 + np.arange(n) * TICK_NS + seg * 2 * TICK_NS
    t[70:] += 5 * TICK_NS  # irregular step inside segment 1
    sw = session_windows(synced_table("p", "s", robot, human, segment=seg, t_ns=t),
                         OBS, PRED, HIST)
    assert sw.stats["irregular_steps"] == 1
    # segment 0: 40 ticks; segment 1 splits into runs of 30 (40..69) and 30 (70..99)
    assert sw.stats["windows"] == (40 - 23) + 2 * (30 - 23)
    assert (np.diff(sw.t_ns, axis=1) == TICK_NS).all()
    np.testing.assert_allclose(np.diff(sw.robot_world[..., 0], axis=1), 0.1, atol=1e-9)
    assert np.isfinite(sw.R).all()


def test_robot_history_and_delayed_robot_inputs() -> None:
    n = 40
    robot, human = straight(n)
    robot[:, 0] = np.arange(n, dtype=float)  # x = row index
    sw = session_windows(synced_table("p", "s", robot, human), OBS, PRED, HIST)
    first = sw.robot_world[:, 0, 0]  # history starts HIST rows before the window
    np.testing.assert_array_equal(first + HIST, sw.robot_world[:, HIST, 0])
    np.testing.assert_array_equal(np.arange(len(first), dtype=float), first)
    tab = windows_table([sw], OBS, PRED, HIST, 4.0)
    wa = window_arrays(tab)
    for delay in (0, 8, OBS - 1 + HIST):
        r = wa.delayed_robot(delay)
        assert r.shape == (len(wa), PRED + 1, 3)
        # row 0 is the robot `delay` ticks before the last observed tick
        np.testing.assert_array_equal(r[:, 0, 0], wa.robot_window[:, OBS - 1, 0] - delay)
        pred = delayed_robot_predict(r, wa.human_world[:, OBS - 1], delay)
        assert pred.shape == (len(wa), PRED, 3)
    with pytest.raises(ValueError, match="robot_history_steps"):
        wa.delayed_robot(OBS + HIST)


def test_haptic_and_depth_null_when_a_tick_lacks_them() -> None:
    n = 40
    robot, human = straight(n)
    hap = np.full((n, 2), 0.01)
    hap[20] = np.nan  # one tick without haptic
    depth_ok = np.ones(n, bool)
    depth_ok[10] = False  # one tick without depth
    sw = session_windows(synced_table("p", "s", robot, human, haptic=hap, depth_ok=depth_ok),
                         OBS, PRED, HIST)

    def observes(row: int) -> np.ndarray:  # windows whose observed ticks include `row`
        return (sw.t_ns[:, :OBS] == T0 + row * TICK_NS).any(axis=1)

    def covers(row: int) -> np.ndarray:  # windows that contain `row` anywhere
        return (sw.t_ns == T0 + row * TICK_NS).any(axis=1)

    # only the observed ticks must have H / D (the model reads them there only)
    np.testing.assert_array_equal(sw.present["H"], ~observes(20))
    np.testing.assert_array_equal(sw.present["D"], ~observes(10))
    assert (covers(20) & sw.present["H"]).any()  # a gap in the future keeps the window
    assert 0 < sw.present["H"].sum() < len(sw.present["H"])
    obs_h = sw.vectors["H"][:, :OBS]
    assert np.isnan(obs_h[~sw.present["H"]]).all() and np.isfinite(obs_h[sw.present["H"]]).all()
    wa = window_arrays(windows_table([sw], OBS, PRED, HIST, 4.0))
    assert np.isnan(wa.vectors["H"][~wa.present["H"]]).all()
    np.testing.assert_allclose(wa.vectors["H"][wa.present["H"]][:, :OBS], 0.01)
    assert (wa.frame_t_ns[~wa.present["D"]] == -1).all()
    ok = wa.frame_t_ns[wa.present["D"]][:, :OBS]
    np.testing.assert_array_equal(ok, wa.t_ns[wa.present["D"]][:, :OBS] - 30_000_000)
    # no haptic device at all: every window's H is null, the windows still exist
    none = session_windows(synced_table("p", "s", robot, human), OBS, PRED, HIST)
    assert len(none.t_ns) == n - 23 and not none.present["H"].any()


# --- shards ------------------------------------------------------------------------------


def test_shards_round_trip_split_and_stale(tmp_path: Path) -> None:
    make_dataset(tmp_path / "synced", {"p01": [150, 40], "p02": [30, 10]})
    wp = windows_params(tmp_path, max_rows=100)
    out = Path(wp.out_dir)
    out.mkdir(parents=True)
    (out / "p99.parquet").write_bytes(b"stale shard of an earlier run")
    summary = build_windows(wp)
    names = sorted(f.name for f in out.glob("*.parquet"))
    assert names == ["p01-000.parquet", "p01-001.parquet", "p02.parquet"]
    assert summary["sessions"]["p01/s000"]["windows"] == 150 - 23
    assert summary["windows_per_participant"] == {"p01": 127 + 17, "p02": 7}
    assert "p02/s001" in summary["no_windows"] and "longest run: 10" in \
        summary["no_windows"]["p02/s001"]
    assert json.loads((out / MANIFEST).read_text())["total_windows"] == 151
    table = load_windows(out)
    assert table.num_rows == 151
    assert table.schema.remove_metadata() == WINDOW_SCHEMA
    keys = list(zip(table["participant"].to_pylist(), table["session"].to_pylist(),
                    table["start_t_ns"].to_pylist(), strict=True))
    assert keys == sorted(keys)
    # the arrays read back equal the arrays computed straight from the synced file
    wa = window_arrays(load_windows(out, sessions=["p01/s001"]))
    direct = session_windows(pq.read_table(tmp_path / "synced/p01/s001.parquet"),
                             OBS, PRED, HIST)
    assert len(wa) == 17 and set(wa.session_id) == {"p01/s001"}
    for name in ("t_ns", "R", "P", "frame_t_ns", "robot_world", "human_world"):
        np.testing.assert_array_equal(getattr(wa, name), getattr(direct, name), err_msg=name)
    np.testing.assert_array_equal(wa.vectors["H"], direct.vectors["H"])
    for letter in ("H", "D"):
        np.testing.assert_array_equal(wa.present[letter], direct.present[letter])
    with pytest.raises(ValueError, match="p02/s001"):
        load_windows(out, sessions=["p02/s001"])  # a session without windows
    # rerun with a bigger shard limit: the split shards of the earlier run disappear
    build_windows(windows_params(tmp_path, max_rows=1000))
    assert sorted(f.name for f in out.glob("*")) == [MANIFEST, "p01.parquet", "p02.parquet"]
    assert load_windows(out).equals(table)


def test_missing_manifest_means_incomplete_run(tmp_path: Path) -> None:
    make_dataset(tmp_path / "synced", {"p01": [30]})
    wp = windows_params(tmp_path)
    build_windows(wp)
    (Path(wp.out_dir) / MANIFEST).unlink()
    with pytest.raises(FileNotFoundError, match="not completed"):
        load_windows(wp.out_dir)


def test_whole_stage_writes_folds_and_normalizers(tmp_path: Path, real_params: Params) -> None:
    make_dataset(tmp_path / "synced", {p: [30, 32, 34, 10] for p in ("a", "b", "c")})
    params = real_params.model_copy(update={
        "windows": windows_params(tmp_path),
        "folds": FoldParams(seed=3, seen_folds=3, val_fraction=0.2,
                            out=str(tmp_path / "folds.json"), norm_dir=str(tmp_path / "norm")),
    })
    result = run_windows_stage(params)
    folds = json.loads((tmp_path / "folds.json").read_text())
    assert folds["excluded"] == result["windows"]["no_windows"]
    assert set(folds["excluded"]) == {"a/s003", "b/s003", "c/s003"}
    assert len(folds["protocols"]["seen"]) == 3 and len(folds["protocols"]["unseen"]) == 3
    assert sorted(f.name for f in (tmp_path / "norm").iterdir()) == \
        [f"{p}-{k}.json" for p in ("seen", "unseen") for k in range(3)]
