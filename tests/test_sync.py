"""The ``sync`` stage (hapticguide.data.ingest.sync): raw MCAP sessions -> 4 Hz Parquet tables.

Checks against the module contract on the tiny simulated profile, on small hand-built
MCAP files (:mod:`mcap_factory`, analytic trajectories) and on the real fixtures under
``/work/shared/fixtures`` (skipped when absent; copied, never written to).
"""

from __future__ import annotations

import copy
import json
import mmap
import shutil
from pathlib import Path

import mcap_factory as mf
import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from real_fixtures import NAV2_MAP, fixture

from hapticguide.cli import main
from hapticguide.config import IngestParams, Params
from hapticguide.data.ingest import depth, mcap_scan
from hapticguide.data.ingest.depth import Downsampler, downsample
from hapticguide.data.ingest.sync import sync_file
from hapticguide.data.schema import synced_schema
from hapticguide.pipeline.sync import SyncError, run_sync
from hapticguide.sim.recorder import session_start_ns

TICK_NS = 250_000_000
POSES = ("robot_x", "robot_y", "robot_yaw", "human_x", "human_y", "human_yaw")


# --- helpers -----------------------------------------------------------------------------
def ingest(params: Params, root: Path, raw: Path | None = None, **update) -> IngestParams:
    """``params.ingest`` with its paths under ``root`` and one worker."""
    topics = update.pop("topics", None)
    if topics is not None:
        update["topics"] = params.ingest.topics.model_copy(update=topics)
    return params.ingest.model_copy(update={
        "raw_dir": str(raw if raw is not None else root / "raw"),
        "out_dir": str(root / "out"), "report": str(root / "reports" / "sync.json"),
        "workers": 1, **update})


def yaw_of(q) -> float:
    return float(np.arctan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z)))


def decode(path: Path, topic: str, fields) -> tuple[np.ndarray, np.ndarray]:
    """Independent decode of ``topic`` (mcap_ros2): stamps (header, else log time) sorted,
    and ``fields(msg)`` per message."""
    t, v = [], []
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, _, m, msg in reader.iter_decoded_messages(topics=[topic], log_time_order=False):
            hdr = getattr(msg, "header", None)
            t.append(hdr.stamp.sec * 1_000_000_000 + hdr.stamp.nanosec if hdr else m.log_time)
            v.append(fields(msg))
    t, v = np.array(t, np.int64), np.array(v, float)
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def pose_fields(msg):
    p = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    return p.position.x, p.position.y, yaw_of(p.orientation)


def twist_fields(msg):
    tw = msg.twist.twist if hasattr(msg, "twist") else msg
    return tw.linear.x, tw.angular.z


def table(entry: dict):
    return pq.read_table(entry["output"])


def frames(tab) -> np.ndarray:
    """Non-null depth frames as (n, h, w)."""
    w = int(tab.schema.metadata[b"depth_width"])
    h = int(tab.schema.metadata[b"depth_height"])
    col = tab.column("depth").drop_null()
    return np.asarray(col.combine_chunks().flatten(), np.uint16).reshape(-1, h, w)


def check_grid(tab) -> None:
    """Ticks on absolute multiples, one tick apart inside segments, a gap between them."""
    t = tab.column("t_ns").to_numpy()
    seg = tab.column("segment").to_numpy()
    assert np.all(t % TICK_NS == 0)
    same = np.diff(seg) == 0
    assert np.all(np.diff(t)[same] == TICK_NS)
    assert np.all(np.diff(seg) >= 0) and seg[0] == 0
    assert set(np.unique(seg).tolist()) == set(range(int(seg.max()) + 1))
    assert np.all(np.abs(np.diff(t)[~same]) > TICK_NS)  # a new segment only after a gap


def sync_one(p: IngestParams, path: Path) -> dict:
    return sync_file(path, Path(p.raw_dir), p)


def expected_valid_ticks(poses: list[np.ndarray], cmd: np.ndarray, gap_ns: int) -> np.ndarray:
    """Ticks where every pose stream is bracketed by samples <= gap apart (or hit exactly)
    and the command is at most gap old: the contract, written independently."""
    start = max(int(s[0]) for s in [*poses, cmd])
    end = min(int(s[-1]) for s in poses)
    ticks = np.arange(-(-start // TICK_NS) * TICK_NS, end + 1, TICK_NS)
    ok = np.ones(ticks.size, bool)
    for s in poses:
        r = np.searchsorted(s, ticks, side="left")
        exact = s[np.minimum(r, s.size - 1)] == ticks
        rr = np.minimum(r, s.size - 1)
        ll = np.maximum(r - 1, 0)
        ok &= exact | ((r > 0) & (r < s.size) & (s[rr] - s[ll] <= gap_ns))
    j = np.searchsorted(cmd, ticks, side="right") - 1
    ok &= (j >= 0) & (ticks - cmd[np.maximum(j, 0)] <= gap_ns)
    return ticks[ok]


# --- the tiny simulated profile ----------------------------------------------------------
@pytest.fixture(scope="module")
def synced_tiny(tiny_run, tmp_path_factory):
    params, results = tiny_run
    root = tmp_path_factory.mktemp("sync_tiny")
    p = ingest(params, root, Path(params.sim.out_dir), workers=2)
    report = run_sync(p, progress=False)
    return params, results, p, report


def test_tiny_profile_syncs_every_session(synced_tiny):
    _, results, p, report = synced_tiny
    assert report["files"] == len(results) == 4
    assert report["ok"] == 4 and report["salvaged"] == 0 and report["skipped"] == 0
    assert report["files"] == report["ok"] + report["salvaged"] + report["skipped"]
    assert report["not_processed"] == []
    assert json.loads(Path(p.report).read_text()) == json.loads(json.dumps(report))
    written = sorted(Path(p.out_dir).glob("*/*.parquet"))
    assert [f.relative_to(p.out_dir).as_posix() for f in written] == sorted(
        f"{r.participant}/{r.session}.parquet" for r in results)
    total = 0
    for e in report["sessions"]:
        assert e["status"] == "ok", e
        assert e["reason"] == ""
        assert Path(e["output"]).is_file()
        total += pq.read_metadata(e["output"]).num_rows
        assert e["ticks"] == pq.read_metadata(e["output"]).num_rows
        assert e["clock_jumps"] == 0 and e["damage"]["corrupt_chunks"] == []
        s = e["streams"]
        for k in ("robot_pose", "human_pose", "haptic"):
            assert s[k]["rate_hz"] == pytest.approx(100, rel=0.05)
        assert s["robot_cmd"]["rate_hz"] == pytest.approx(10, rel=0.05)
        assert s["depth"]["rate_hz"] == pytest.approx(4, rel=0.1)
        assert e["modalities"] == {"haptic": True, "depth": True}
    assert report["ticks"] == total


def test_tiny_tables_schema_metadata_and_grid(synced_tiny):
    _, results, p, _ = synced_tiny
    w, h = p.depth_size
    want = synced_schema(w, h, {})
    for r in results:
        tab = pq.read_table(Path(p.out_dir) / r.participant / f"{r.session}.parquet")
        assert [(f.name, f.type, f.nullable) for f in tab.schema] == \
            [(f.name, f.type, f.nullable) for f in want]
        meta = {k.decode(): v.decode() for k, v in tab.schema.metadata.items()}
        assert meta["participant"] == r.participant and meta["session"] == r.session
        assert meta["source"] == "sim"
        assert Path(meta["raw_file"]).name == Path(r.path).name
        assert float(meta["tick_hz"]) == 4.0
        assert (int(meta["depth_width"]), int(meta["depth_height"])) == (w, h)
        n = tab.num_rows
        assert r.duration_s * 4 - 4 <= n <= r.duration_s * 4 + 1
        check_grid(tab)
        t = tab.column("t_ns").to_numpy()
        assert np.all(np.diff(t) > 0)
        for c in (*POSES, "v_l", "v_r"):
            assert np.isfinite(tab.column(c).to_numpy()).all()


def test_tiny_poses_follow_the_raw_mocap_and_the_truth(synced_tiny):
    params, results, p, _ = synced_tiny
    for order, r in enumerate(results):
        tab = pq.read_table(Path(p.out_dir) / r.participant / f"{r.session}.parquet")
        t = tab.column("t_ns").to_numpy()
        k = (t - session_start_ns(params.sim, order)) // TICK_NS
        for who, topic, truth in (("robot", "/vicon/robot/pose", r.ticks.robot),
                                  ("human", "/vicon/human/pose", r.ticks.torso)):
            rt, rv = decode(Path(r.path), topic, pose_fields)
            x, y = tab.column(f"{who}_x").to_numpy(), tab.column(f"{who}_y").to_numpy()
            yaw = tab.column(f"{who}_yaw").to_numpy()
            # linear interpolation of the raw samples around each tick
            np.testing.assert_allclose(x, np.interp(t, rt, rv[:, 0]), atol=1e-6)
            np.testing.assert_allclose(y, np.interp(t, rt, rv[:, 1]), atol=1e-6)
            # close to the nearest raw sample and to the simulator's truth at the tick
            near = np.abs(rt[None, :] - t[:, None]).argmin(axis=1)
            close = np.abs(rt[near] - t) < 15_000_000
            assert close.mean() > 0.8
            assert np.all(np.hypot(x - rv[near, 0], y - rv[near, 1])[close] < 0.02)
            dyaw = np.angle(np.exp(1j * (yaw - rv[near, 2])))
            assert np.all(np.abs(dyaw[close]) < np.radians(3))
            assert np.all(np.hypot(x - truth[k, 0], y - truth[k, 1])[close] < 0.02)
            assert np.all(np.abs(yaw) <= np.pi)


def test_tiny_wheel_speeds_from_held_cmd_vel(synced_tiny):
    _, results, p, _ = synced_tiny
    half = p.wheel_base_m / 2
    r = results[0]
    tab = pq.read_table(Path(p.out_dir) / r.participant / f"{r.session}.parquet")
    t = tab.column("t_ns").to_numpy()
    vl, vr = tab.column("v_l").to_numpy(), tab.column("v_r").to_numpy()
    ct, cv = decode(Path(r.path), "/cmd_vel", twist_fields)  # Twist: log time
    # one tick by hand: the last command at or before it
    i = len(t) // 2
    last = np.flatnonzero(ct <= t[i])[-1]
    v, om = cv[last]
    assert t[i] - ct[last] <= 0.5e9
    assert vl[i] == pytest.approx(v - om * half, abs=1e-12)
    assert vr[i] == pytest.approx(v + om * half, abs=1e-12)
    # and all ticks
    j = np.searchsorted(ct, t, side="right") - 1
    np.testing.assert_allclose(vl, cv[j, 0] - cv[j, 1] * half, atol=1e-12)
    np.testing.assert_allclose(vr, cv[j, 0] + cv[j, 1] * half, atol=1e-12)
    assert np.ptp(vr - vl) > 0  # the robot turns at some point: omega is used


def test_tiny_depth_and_haptic_columns(synced_tiny):
    *_, p, report = synced_tiny
    for e in report["sessions"]:
        tab = table(e)
        d = frames(tab)
        assert d.dtype == np.uint16 and d.shape[1:] == (p.depth_size[1], p.depth_size[0])
        assert d.shape[0] >= 0.8 * tab.num_rows
        assert any((f == 0).any() and (f > 0).any() for f in d)
        assert d.max() < 20000  # mm, inside a 6 m room
        t = tab.column("t_ns").to_numpy()
        dt = tab.column("depth_t_ns").to_numpy(zero_copy_only=False)
        has = tab.column("depth").is_valid().to_numpy(zero_copy_only=False)
        assert np.array_equal(has, ~np.isnan(dt))
        # causal: the newest frame at or before the tick, never one stamped after it; the
        # tiny profile's camera is triggered, so that is the tick's own frame (mid-exposure)
        assert np.all(dt[has] <= t[has])
        assert np.all(t[has] - dt[has] <= p.depth_tolerance_s * 1e9)
        assert np.median(t[has] - dt[has]) <= 5e6
        assert e["depth"]["frames"] == e["streams"]["depth"]["kept"]
        assert 0 < e["depth"]["used"] <= e["depth"]["frames"]
        rx = tab.column("r_x").to_numpy(zero_copy_only=False)
        assert np.isfinite(rx).mean() > 0.9
        assert np.nanmax(np.abs(rx)) < 0.2


# --- depth -------------------------------------------------------------------------------
def test_downsample_never_blends_invalid_pixels():
    mm = np.zeros((480, 640), np.float32)
    mm[:, 325:] = 2000  # block column 32 (x 320..329) is half valid, 33+ fully valid
    out = downsample(mm, (64, 48))
    assert out.shape == (48, 64) and out.dtype == np.uint16
    assert set(np.unique(out).tolist()) == {0, 2000}
    assert np.all(out[:, :32] == 0) and np.all(out[:, 32:] == 2000)  # 50 % valid: kept
    mm[:, 325] = 0  # block column 32 now 40 % valid: invalid, not 800 mm
    out = downsample(mm, (64, 48))
    assert np.all(out[:, 32] == 0) and np.all(out[:, 33:] == 2000)
    rng = np.random.default_rng(0)
    speckle = np.where(rng.random((480, 640)) < 0.6, 2000, 0).astype(np.float32)
    for size in ((64, 48), (50, 37)):  # integer and non-integer scale factors
        assert set(np.unique(downsample(speckle, size)).tolist()) <= {0, 2000}


def test_downsample_averages_valid_pixels_only():
    mm = np.zeros((4, 4), np.float32)
    mm[:2, :2] = [[1000, 3000], [0, 2000]]  # 3 of 4 valid: mean of the valid = 2000
    mm[:2, 2:] = [[1000, 0], [0, 0]]  # 1 of 4 valid: invalid
    mm[2:, :2] = [[500, 0], [0, 700]]  # 2 of 4 valid: 600
    mm[2:, 2:] = 4000
    assert downsample(mm, (2, 2)).tolist() == [[2000, 0], [600, 4000]]


def test_downsample_uint16_path_is_bit_identical_to_the_float_path(monkeypatch):
    """uint16 frames that the output tiles in whole blocks take the uint16-mask path; the
    result must be the float path's, bit for bit (also past 2**24 block sums), and a
    session's frames reduced together (in batches) must be each frame's own result."""
    monkeypatch.setattr(depth, "_BATCH", 4)
    rng = np.random.default_rng(3)
    frames, sizes = [], ((32, 24), (64, 48), (50, 37))
    for size in sizes:
        for top in (9000, 65535):
            mm = np.where(rng.random((480, 640)) < 0.55, rng.integers(1, top, (480, 640)), 0)
            mm = mm.astype(np.uint16)
            np.testing.assert_array_equal(downsample(mm, size),
                                          downsample(mm.astype(np.float32), size))
            frames.append(mm)
    session = Downsampler(sizes[0])
    for mm in frames:
        session.add(mm)
    np.testing.assert_array_equal(session.frames(),
                                  np.stack([downsample(mm, sizes[0]) for mm in frames]))


@pytest.fixture(scope="module")
def depth_encodings(real_params, tmp_path_factory):
    root = tmp_path_factory.mktemp("depth_enc")
    # half the factory's 128x96 frames, so every output pixel is one exact 2x2 block
    p = ingest(real_params, root, min_ticks=5, depth_size=(64, 48))
    out = {}
    for enc in ("16UC1", "32FC1", "png16", "png32"):
        s = mf.build_session(4.0, depth=enc, session=enc)
        e = sync_one(p, mf.write_mcap(root / "raw" / "px" / f"{enc}.mcap", s))
        assert e["status"] == "ok", e
        out[enc] = table(e)
    return out


def test_a_colour_image_on_the_depth_topic_is_refused_by_name(real_params, tmp_path):
    """A decoding error is not file damage: the reason names the encoding, not truncation."""
    p = ingest(real_params, tmp_path, min_ticks=5)
    e = sync_one(p, mf.write_mcap(tmp_path / "raw" / "px" / "rgb.mcap",
                                  mf.build_session(4.0, depth="rgb8", session="rgb")))
    assert e["status"] == "skipped"
    assert "encoding 'rgb8' is not supported" in e["reason"]
    assert "truncated" not in e["reason"]


def test_depth_16uc1_frames_are_the_matching_downsampled_frame(depth_encodings):
    tab = depth_encodings["16UC1"]
    d = frames(tab)
    dt = tab.column("depth_t_ns").drop_null().to_numpy()
    k = (dt - mf.T0_NS - 10_000_000) // TICK_NS  # frames are stamped at 10 ms + k * 250 ms
    assert np.all(dt == mf.T0_NS + 10_000_000 + k * TICK_NS)
    assert d.shape[0] == tab.num_rows >= 12
    for f, kk in zip(d, k, strict=True):
        np.testing.assert_array_equal(f, mf.depth_frame_mm(int(kk))[::2, ::2])


@pytest.mark.parametrize("enc", ["32FC1", "png16"])
def test_depth_encodings_decode_to_the_same_mm_frames(depth_encodings, enc):
    ref, other = depth_encodings["16UC1"], depth_encodings[enc]
    assert other.column("depth_t_ns").equals(ref.column("depth_t_ns"))
    np.testing.assert_array_equal(frames(other), frames(ref))


def test_depth_compressed_32fc1_inverse_depth_png(depth_encodings):
    ref, other = frames(depth_encodings["16UC1"]), frames(depth_encodings["png32"])
    assert np.array_equal(ref == 0, other == 0)
    assert np.abs(ref.astype(int) - other.astype(int)).max() <= 2  # quantisation


# --- the scanner -------------------------------------------------------------------------
def test_scan_delivers_every_message_in_file_order(tiny_run, monkeypatch):
    """The scan's own record parser against ``mcap``'s StreamReader: the same messages in
    the same order, numbered by file position; giving file pages back to the OS on the way
    (done every 16 MiB, here after every chunk) changes nothing."""
    path = Path(tiny_run[1][0].path)
    topics, want = {}, []
    with path.open("rb") as fh:
        for rec in StreamReader(fh).records:
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                want.append((topics[rec.channel_id], rec.log_time, rec.data))

    def read() -> tuple[list, mcap_scan.ScanResult]:
        got: list = []

        def keep(topic: str):
            return lambda seq, log_time, data: got.append((seq, topic, log_time, bytes(data)))

        return got, mcap_scan.scan(path, {t: keep(t) for t in set(topics.values())})

    got, result = read()
    assert [g[0] for g in got] == list(range(len(want)))
    assert [g[1:] for g in got] == want
    assert not result.damage.damaged and sum(result.messages.values()) == len(want)
    monkeypatch.setattr(mcap_scan, "_RELEASE_BYTES", mmap.PAGESIZE)
    assert read()[0] == got


# --- damaged files -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def damaged(tiny_run, tmp_path_factory):
    """The first simulated session: full, cut at 60 %, with one corrupt chunk, and with one
    chunk's opcode flipped (0x06 -> 0x16: an unknown record a reader skips by its length)."""
    params, results = tiny_run
    src = Path(results[0].path)
    data = src.read_bytes()
    with src.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 5
    out = {}
    for kind in ("full", "truncated", "corrupt", "lost"):
        root = tmp_path_factory.mktemp(kind)
        f = root / "raw" / "p01" / "s001.mcap"
        f.parent.mkdir(parents=True)
        if kind == "full":
            f.write_bytes(data)
        elif kind == "truncated":
            f.write_bytes(data[: int(len(data) * 0.6)])
        elif kind == "lost":
            b = bytearray(data)
            assert b[chunks[1].chunk_start_offset] == 0x06
            b[chunks[1].chunk_start_offset] = 0x16
            f.write_bytes(bytes(b))
            out["lost_chunk"] = chunks[1]
        else:
            mid = chunks[len(chunks) // 2]
            b = bytearray(data)
            at = mid.chunk_start_offset + mid.chunk_length // 2  # inside the zstd payload
            b[at : at + 64] = bytes(64)
            f.write_bytes(bytes(b))
            out["chunk"] = mid
        p = ingest(params, root, min_ticks=5)
        out[kind] = (p, run_sync(p, progress=False)["sessions"][0])
    return out


def test_truncated_file_is_salvaged(damaged):
    _, full = damaged["full"]
    p, e = damaged["truncated"]
    assert full["status"] == "ok"
    assert e["status"] == "salvaged"
    assert "truncated" in e["reason"]
    assert e["damage"]["truncated"] is True
    assert 0 < e["ticks"] < full["ticks"]
    out = Path(p.out_dir) / "p01" / "s001.parquet"
    assert Path(e["output"]) == out and out.is_file()
    assert json.loads(Path(p.report).read_text())["salvaged"] == 1
    # what was kept is the same as in the complete file
    tt, tf = table(e), table(full)
    t, t_full = tt.column("t_ns").to_numpy(), tf.column("t_ns").to_numpy()
    assert set(t.tolist()) <= set(t_full.tolist())
    keep = np.isin(t_full, t[:-4])
    for c in POSES:
        np.testing.assert_allclose(tt.column(c).to_numpy()[:-4],
                                   tf.column(c).to_numpy()[keep], atol=1e-9)
    check_grid(tt)


def test_corrupt_chunk_is_skipped_and_the_rest_used(damaged):
    _, full = damaged["full"]
    _, trunc = damaged["truncated"]
    _, e = damaged["corrupt"]
    chunk = damaged["chunk"]
    assert e["status"] == "salvaged"
    assert "corrupt" in e["reason"]
    assert e["damage"]["truncated"] is False
    bad = e["damage"]["corrupt_chunks"]
    assert len(bad) == 1
    assert bad[0]["start_ns"] == chunk.message_start_time
    assert bad[0]["end_ns"] == chunk.message_end_time
    assert bad[0]["start_ns"] < bad[0]["end_ns"]
    assert trunc["ticks"] < e["ticks"] <= full["ticks"]
    t = table(e).column("t_ns").to_numpy()
    assert t.min() < bad[0]["start_ns"] and t.max() > bad[0]["end_ns"]  # both sides used
    check_grid(table(e))


def test_a_chunk_the_summary_lists_but_the_scan_skipped_is_damage(damaged):
    _, full = damaged["full"]
    _, e = damaged["lost"]
    chunk = damaged["lost_chunk"]
    assert full["damage"]["messages_listed"] == full["damage"]["messages_read"] > 0
    assert full["damage"]["count_mismatch"] == {}
    assert e["status"] == "salvaged"
    (bad,) = e["damage"]["corrupt_chunks"]
    assert (bad["start_ns"], bad["end_ns"]) == (chunk.message_start_time,
                                                chunk.message_end_time)
    assert "chunk index" in bad["reason"]
    d = e["damage"]
    lost = d["messages_listed"] - d["messages_read"]
    assert lost > 0 and d["messages_listed"] == full["damage"]["messages_listed"]
    assert sum(c["listed"] - c["read"] for c in d["count_mismatch"].values()) == lost
    assert f"the summary lists {d['messages_listed']} messages" in e["reason"]
    assert e["ticks"] <= full["ticks"]


# --- bad files ---------------------------------------------------------------------------
def test_missing_required_topic_is_skipped_with_stream_and_topics(real_params, tmp_path):
    s = mf.build_session(4.0)
    s.entries = [e for e in s.entries if e.stream != "robot_cmd"]
    f = mf.write_mcap(tmp_path / "raw" / "px" / "nocmd.mcap", s)
    p = ingest(real_params, tmp_path, on_error="skip")
    report = run_sync(p, progress=False)
    e = report["sessions"][0]
    assert e["status"] == "skipped"
    assert "robot_cmd" in e["reason"] and "/cmd_vel" in e["reason"]
    assert "/vicon/robot/pose" in e["reason"] and "/haptic/position" in e["reason"]
    assert not list(Path(p.out_dir).glob("*/*.parquet"))
    # on_error: fail stops with the file named, after writing the report
    p = ingest(real_params, tmp_path, on_error="fail")
    with pytest.raises(SyncError, match=r"nocmd\.mcap") as err:
        run_sync(p, progress=False)
    assert "robot_cmd" in str(err.value)
    rep = json.loads(Path(p.report).read_text())
    assert rep["files"] == 1 and rep["skipped"] == 1
    assert rep["sessions"][0]["file"] == str(f)
    assert rep["sessions"][0]["status"] == "skipped"


def test_on_error_fail_accounts_for_files_not_processed(real_params, tmp_path):
    mf.write_mcap(tmp_path / "raw" / "a" / "a.mcap", mf.Session([], empty_topics=("robot_pose",)))
    mf.write_mcap(tmp_path / "raw" / "b" / "b.mcap", mf.build_session(8.0, participant="b"))
    p = ingest(real_params, tmp_path, on_error="fail")
    with pytest.raises(SyncError, match=r"a\.mcap"):
        run_sync(p, progress=False)
    rep = json.loads(Path(p.report).read_text())
    assert rep["files"] == 2
    assert rep["sessions"][0]["status"] == "skipped"
    assert rep["files"] == (rep["ok"] + rep["salvaged"] + rep["skipped"]
                            + len(rep["not_processed"]))


def test_unsupported_type_and_encoding_real_fixtures(real_params, tmp_path):
    def run(name: str, topics: dict, tag: str) -> dict:
        raw = tmp_path / tag / "raw" / "someone"
        raw.mkdir(parents=True)
        shutil.copy(fixture(name), raw / name)
        p = ingest(real_params, tmp_path / tag, raw.parent, on_error="skip", topics=topics)
        rep = run_sync(p, progress=False)
        assert (rep["files"], rep["skipped"], rep["ok"], rep["salvaged"]) == (1, 1, 0, 0)
        assert json.loads(Path(p.report).read_text())["skipped"] == 1
        assert not list(Path(p.out_dir).glob("*/*.parquet"))
        assert rep["sessions"][0]["status"] == "skipped"
        return rep["sessions"][0]

    def on(topic: str) -> dict:
        return {"robot_pose": topic, "human_pose": topic, "robot_cmd": topic,
                "haptic": None, "depth": None}

    talker = run("real_rosbag2_talker.mcap", on("/topic"), "type")
    assert "std_msgs/msg/String" in talker["reason"] and "robot_pose" in talker["reason"]
    for ty in ("geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry"):
        assert ty in talker["reason"]  # the supported types are listed
    wrong = run("real_rosbag2_wrong_encoding.mcap", on("/test_topic"), "encoding")
    assert "'wrong_format'" in wrong["reason"] and "cdr" in wrong["reason"]
    # the topic map of the nav2 robot: the talker lacks /odom entirely
    missing = run("real_rosbag2_talker.mcap", NAV2_MAP, "missing")
    assert "'robot_pose'" in missing["reason"]
    assert "/odom" in missing["reason"] and "/rosout" in missing["reason"]


def test_on_error_skip_goes_on_past_a_bad_file(real_params, tmp_path):
    mf.write_mcap(tmp_path / "raw" / "px" / "good.mcap", mf.build_session(8.0))
    bad = tmp_path / "raw" / "px" / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file\n" * 40)
    p = ingest(real_params, tmp_path, on_error="skip")
    rep = run_sync(p, progress=False)
    assert (rep["files"], rep["ok"], rep["skipped"]) == (2, 1, 1)
    by = {Path(e["file"]).name: e for e in rep["sessions"]}
    assert by["bad.mcap"]["status"] == "skipped"
    assert "not an MCAP" in by["bad.mcap"]["reason"]
    assert by["good.mcap"]["status"] == "ok"
    assert (Path(p.out_dir) / "px" / "s1.parquet").is_file()
    assert json.loads(Path(p.report).read_text())["sessions"] == json.loads(
        json.dumps(rep["sessions"]))


# --- the real nav2 recording -------------------------------------------------------------
@pytest.fixture(scope="module")
def nav2(tmp_path_factory):
    root = tmp_path_factory.mktemp("nav2")
    f = root / "raw" / "someone" / "x.mcap"
    f.parent.mkdir(parents=True)
    shutil.copy(fixture("real_nav2_turtlebot.mcap"), f)
    amcl = decode(f, "/amcl_pose", pose_fields)
    odom = decode(f, "/odom", pose_fields)
    twist = decode(f, "/odom", twist_fields)
    return root, f, amcl, odom, twist


@pytest.mark.parametrize("max_gap", [2.0, 0.5])
def test_nav2_real_recording_syncs_with_topic_map(real_params, nav2, max_gap):
    root, _, (at, av), (ot, ov), (tt, tv) = nav2
    p = ingest(real_params, root / f"g{max_gap}", root / "raw", topics=NAV2_MAP,
               max_gap_s=max_gap, min_ticks=5)
    e = run_sync(p, progress=False)["sessions"][0]
    assert e["status"] in ("ok", "salvaged"), e
    assert e["participant"] == "someone" and e["session"] == "x" and e["source"] == "real"
    assert e["modalities"] == {"haptic": False, "depth": False}
    tab = table(e)
    meta = tab.schema.metadata
    assert meta[b"participant"] == b"someone" and meta[b"source"] == b"real"
    for c in ("r_x", "r_y", "depth_t_ns", "depth"):
        assert tab.column(c).null_count == tab.num_rows
    check_grid(tab)
    t = tab.column("t_ns").to_numpy()
    gap = round(max_gap * 1e9)
    np.testing.assert_array_equal(t, expected_valid_ticks([ot, at], tt, gap))
    # no tick inside an /amcl_pose gap longer than max_gap
    r = np.searchsorted(at, t)
    exact = at[np.minimum(r, at.size - 1)] == t
    assert np.all(exact | (at[np.minimum(r, at.size - 1)] - at[r - 1] <= gap))
    seg = tab.column("segment").to_numpy()
    assert e["segments"] == seg.max() + 1 >= 2
    big = np.flatnonzero(np.diff(at) > gap)
    assert big.size >= 2 and e["grid_ticks"] > e["ticks"]
    # values: interpolated odometry / amcl poses, wheel speeds from the odometry twist
    np.testing.assert_allclose(tab.column("robot_x").to_numpy(), np.interp(t, ot, ov[:, 0]),
                               atol=1e-9)
    np.testing.assert_allclose(tab.column("human_y").to_numpy(), np.interp(t, at, av[:, 1]),
                               atol=1e-9)
    j = np.searchsorted(tt, t, side="right") - 1
    half = p.wheel_base_m / 2
    np.testing.assert_allclose(tab.column("v_r").to_numpy(), tv[j, 0] + tv[j, 1] * half,
                               atol=1e-12)


def test_nav2_with_default_gap_is_too_short_for_a_strict_min_ticks(real_params, nav2):
    root, *_ = nav2
    # /amcl_pose is ~1.6 Hz: at max_gap 0.5 only its 0.3 s stretches give valid ticks
    p = ingest(real_params, root / "strict", root / "raw", topics=NAV2_MAP, min_ticks=60,
               on_error="skip")
    e = run_sync(p, progress=False)["sessions"][0]
    assert e["status"] == "skipped" and e["reason"].startswith("too short")
    assert e["ticks"] < 60 and e["grid_ticks"] > 300
    assert not Path(p.out_dir, "someone", "x.parquet").exists()


# --- hand-built sessions -----------------------------------------------------------------
def test_custom_session_matches_analytic_truth(real_params, tmp_path):
    """The yaw sweeps through +-pi: interpolation must take the short way round."""
    p = ingest(real_params, tmp_path)
    e = sync_one(p, mf.write_mcap(tmp_path / "raw" / "px" / "a.mcap", mf.build_session(8.0)))
    assert e["status"] == "ok" and e["source"] == "sim" and e["participant"] == "px"
    tab = table(e)
    t = (tab.column("t_ns").to_numpy() - mf.T0_NS) / 1e9
    assert tab.num_rows == 31  # ticks 0.25 .. 7.75 s
    for who, truth in (("robot", mf.robot_truth(t)), ("human", mf.human_truth(t))):
        np.testing.assert_allclose(tab.column(f"{who}_x").to_numpy(), truth[:, 0], atol=1e-4)
        np.testing.assert_allclose(tab.column(f"{who}_y").to_numpy(), truth[:, 1], atol=1e-4)
        dyaw = np.angle(np.exp(1j * (tab.column(f"{who}_yaw").to_numpy() - truth[:, 2])))
        assert np.abs(dyaw).max() < 1e-3
    r_x = tab.column("r_x").to_numpy()
    np.testing.assert_allclose(r_x, mf.haptic_truth(t)[:, 0], atol=1e-5)
    assert tab.column("depth").null_count == tab.num_rows  # no depth topic in the file


def test_command_gap_splits_and_missing_depth_frame_is_null(real_params, tmp_path):
    """Commands at 17 ms + k * 100 ms; none published in [3.0, 4.2) s: the held command
    at 2.917 s is too old (> max_gap 0.5 s) for the ticks 3.5, 3.75 and 4.0 s. Depth frames
    are stamped 10 ms after each tick, so a tick uses the frame of the tick before (the newest
    at or before it, 240 ms old). Frame 20 (stamped 5.01 s) is missing: the tick at 5.25 s
    would use it; the one before (4.76 s) is older than the tolerance (0.3 s), so no depth."""
    s = mf.build_session(8.0, depth="16UC1")
    s.entries = [e for e in s.entries if not (
        (e.stream == "robot_cmd" and 3.0e9 <= e.stamp_ns - mf.T0_NS < 4.2e9)
        or (e.stream == "depth" and e.frame == 20))]
    p = ingest(real_params, tmp_path)
    e = sync_one(p, mf.write_mcap(tmp_path / "raw" / "px" / "gap.mcap", s))
    assert e["status"] == "ok"
    tab = table(e)
    t_s = (tab.column("t_ns").to_numpy() - mf.T0_NS) / 1e9
    expected = [k * 0.25 for k in range(1, 32) if k not in (14, 15, 16)]
    np.testing.assert_allclose(t_s, expected)
    assert tab.column("segment").to_numpy().tolist() == [0] * 13 + [1] * 15
    assert e["segments"] == 2 and e["grid_ticks"] == 31 and e["ticks"] == 28
    # the tick at 3.25 s still holds the command published at 2.917 s
    i = int(np.flatnonzero(np.isclose(t_s, 3.25))[0])
    v, om = mf.cmd_truth(np.array([2.917]))[0]
    assert tab.column("v_l")[i].as_py() == pytest.approx(v - om * p.wheel_base_m / 2, abs=1e-12)
    has = tab.column("depth").is_valid().to_numpy(zero_copy_only=False)
    assert has[~np.isclose(t_s, 5.25)].all() and not has[np.isclose(t_s, 5.25)].any()
    depth_t = tab.column("depth_t_ns").to_numpy(zero_copy_only=False)[has]
    np.testing.assert_allclose((tab.column("t_ns").to_numpy()[has] - depth_t) / 1e9, 0.24)
    assert e["depth"]["dropped_estimate"] == 1
    assert e["depth"]["frames"] == 31 and e["depth"]["used"] == 27


def test_nonfinite_poses_are_dropped_and_counted(real_params, tmp_path):
    p = ingest(real_params, tmp_path)
    clean = sync_one(p, mf.write_mcap(tmp_path / "raw" / "c" / "c.mcap",
                                      mf.build_session(8.0, participant="c")))
    s = mf.build_session(8.0)
    human = [e for e in s.entries if e.stream == "human_pose"]
    robot = [e for e in s.entries if e.stream == "robot_pose"]
    for e in human[100:700:60]:  # 10 samples with NaN x
        e.values = (float("nan"), *e.values[1:])
    robot[300].values = (robot[300].values[0], float("inf"), robot[300].values[2])
    e = sync_one(p, mf.write_mcap(tmp_path / "raw" / "px" / "nan.mcap", s))
    assert e["status"] == "salvaged"
    assert "non-finite" in e["reason"]
    assert e["streams"]["human_pose"]["nonfinite"] == 10
    assert e["streams"]["robot_pose"]["nonfinite"] == 1
    assert e["streams"]["human_pose"]["kept"] == e["streams"]["human_pose"]["received"] - 10
    assert e["ticks"] == clean["ticks"]  # isolated samples: nothing else lost
    tab = table(e)
    for c in (*POSES, "v_l", "v_r"):
        assert np.isfinite(tab.column(c).to_numpy()).all()
    t = (tab.column("t_ns").to_numpy() - mf.T0_NS) / 1e9
    np.testing.assert_allclose(tab.column("human_x").to_numpy(), mf.human_truth(t)[:, 0],
                               atol=1e-4)


def test_empty_session_is_skipped(real_params, tmp_path):
    s = mf.Session([], empty_topics=tuple(mf.TOPICS))
    p = ingest(real_params, tmp_path, on_error="skip")
    mf.write_mcap(tmp_path / "raw" / "px" / "empty.mcap", s)
    e = run_sync(p, progress=False)["sessions"][0]
    assert e["status"] == "skipped" and e["reason"].startswith("empty")
    assert "robot_pose" in e["reason"]


def test_too_short_session_is_skipped(real_params, tmp_path):
    p = ingest(real_params, tmp_path, on_error="skip")
    mf.write_mcap(tmp_path / "raw" / "px" / "short.mcap", mf.build_session(3.0))
    rep = run_sync(p, progress=False)
    e = rep["sessions"][0]
    assert e["status"] == "skipped" and e["reason"].startswith("too short")
    assert 0 < e["ticks"] < p.min_ticks and str(p.min_ticks) in e["reason"]
    assert rep["ticks"] == 0 and not list(Path(p.out_dir).glob("*/*.parquet"))


def test_out_of_order_and_duplicate_stamps(real_params, tmp_path):
    p = ingest(real_params, tmp_path)
    clean = sync_one(p, mf.write_mcap(tmp_path / "raw" / "c" / "c.mcap",
                                      mf.build_session(8.0, participant="c")))
    s = mf.build_session(8.0)
    ent = s.entries
    pos = {k: [i for i, e in enumerate(ent) if e.stream == k]
           for k in ("robot_pose", "human_pose", "robot_cmd")}
    for k, a, b in (("human_pose", 50, 51), ("human_pose", 400, 401),
                    ("robot_pose", 200, 203), ("robot_cmd", 30, 31)):
        i, j = pos[k][a], pos[k][b]
        ent[i], ent[j] = ent[j], ent[i]
    dups = sorted([pos["robot_pose"][500], pos["human_pose"][600], pos["human_pose"][650]],
                  reverse=True)
    for i in dups:  # from the back, so earlier positions stay valid
        ent.insert(i + 1, copy.deepcopy(ent[i]))
    e = sync_one(p, mf.write_mcap(tmp_path / "raw" / "px" / "messy.mcap", s))
    assert e["status"] == "ok" and e["reason"] == ""
    st = e["streams"]
    assert st["human_pose"]["reordered"] == 2 and st["robot_pose"]["reordered"] == 2
    assert st["robot_cmd"]["reordered"] == 1
    assert st["robot_pose"]["duplicates"] == 1 and st["human_pose"]["duplicates"] == 2
    assert st["haptic"]["duplicates"] == 0 and st["haptic"]["reordered"] == 0
    assert e["clock_jumps"] == 0
    tab, ref = table(e), table(clean)
    t = tab.column("t_ns").to_numpy()
    assert np.all(np.diff(t) == TICK_NS)
    for c in ("t_ns", "segment", *POSES, "v_l", "v_r", "r_x"):
        np.testing.assert_array_equal(tab.column(c).to_numpy(), ref.column(c).to_numpy())


JUMP_AT_NS = mf.T0_NS + 8_000_000_000
JUMP_NS = 100_000_000_000


def _jumped_session() -> mf.Session:
    s = mf.build_session(16.0, depth="16UC1")
    for e in s.entries:  # one clock for the robot and the recorder: everything jumps
        if e.stamp_ns >= JUMP_AT_NS:
            e.stamp_ns -= JUMP_NS
            e.log_ns -= JUMP_NS
    return s


@pytest.fixture(scope="module")
def clock_jump(real_params, tmp_path_factory):
    root = tmp_path_factory.mktemp("jump")
    p = ingest(real_params, root)
    e = sync_one(p, mf.write_mcap(root / "raw" / "px" / "jump.mcap", _jumped_session()))
    return p, e


def test_clock_jump_splits_the_session(clock_jump):
    p, e = clock_jump
    assert e["status"] == "ok"
    assert e["clock_jumps"] >= 1 and e["segments"] >= 2
    tab = table(e)
    t = tab.column("t_ns").to_numpy()
    seg = tab.column("segment").to_numpy()
    before = (t >= mf.T0_NS) & (t < JUMP_AT_NS)
    after = (t >= mf.T0_NS - JUMP_NS + 8_000_000_000) & (t < mf.T0_NS - JUMP_NS + 16e9)
    assert np.all(before | after)  # no tick between the two epochs
    assert before.sum() >= 28 and after.sum() >= 28
    assert not set(seg[before]) & set(seg[after])  # no segment spans the jump
    for s in np.unique(seg):
        assert np.all(np.diff(t[seg == s]) == TICK_NS)
    # each tick carries the pose of its own epoch
    true_t = np.where(after, t + JUMP_NS, t)
    truth = mf.robot_truth((true_t - mf.T0_NS) / 1e9)
    np.testing.assert_allclose(tab.column("robot_x").to_numpy(), truth[:, 0], atol=1e-4)
    dt = tab.column("depth_t_ns").to_numpy(zero_copy_only=False)
    assert np.nanmax(t - dt) <= p.depth_tolerance_s * 1e9
    assert not np.any(dt > t)  # never a frame stamped after the tick


def test_clock_jump_is_counted_once(clock_jump):
    assert clock_jump[1]["clock_jumps"] == 1


def test_clock_jump_is_not_counted_as_dropped_depth_frames(clock_jump):
    assert clock_jump[1]["depth"]["dropped_estimate"] == 0


def test_header_only_clock_jump_is_reported_not_silent(real_params, tmp_path):
    """Stamped streams jump back, the command (a Twist: log time) does not: the epoch after
    the jump has no common time base. Its loss must be reported, the file salvaged."""
    s = mf.build_session(16.0)
    for e in s.entries:
        if e.stamp_ns >= JUMP_AT_NS:
            e.stamp_ns -= JUMP_NS  # header stamps only; log times run on
    p = ingest(real_params, tmp_path)
    e = sync_one(p, mf.write_mcap(tmp_path / "raw" / "px" / "mixed.mcap", s))
    assert e["status"] == "salvaged"
    assert "yield no ticks" in e["reason"] and e["epochs_without_ticks"]
    t = table(e).column("t_ns").to_numpy()
    assert t.min() >= mf.T0_NS and t.max() < JUMP_AT_NS  # the ticks before the jump remain


def test_depth_channel_without_frames_gives_null_depth(real_params, tmp_path):
    s = mf.build_session(8.0)
    s.empty_topics = ("depth",)
    mf.write_mcap(tmp_path / "raw" / "px" / "nodepth.mcap", s)
    p = ingest(real_params, tmp_path, on_error="skip")
    e = run_sync(p, progress=False)["sessions"][0]
    assert e["status"] == "ok"
    assert table(e).column("depth").null_count == e["ticks"] > 0


def test_same_session_twice_keeps_the_first_output(real_params, tmp_path):
    s = mf.build_session(8.0)
    mf.write_mcap(tmp_path / "raw" / "a" / "x.mcap", s)
    mf.write_mcap(tmp_path / "raw" / "b" / "y.mcap", s)  # same session metadata
    p = ingest(real_params, tmp_path, on_error="skip")
    rep = run_sync(p, progress=False)
    first, second = rep["sessions"]
    assert second["status"] == "skipped" and "same participant/session" in second["reason"]
    assert first["status"] == "ok"
    assert Path(first["output"]).is_file()


# --- command line ------------------------------------------------------------------------
def test_cli_sync_exit_codes(real_params, tmp_path, capsys):
    data = real_params.model_dump(mode="json")
    data["ingest"].update(workers=1, on_error="fail")
    params_yaml = tmp_path / "params.yaml"
    params_yaml.write_text(yaml.safe_dump(data))
    raw, out, rep = tmp_path / "raw", tmp_path / "out", tmp_path / "rep" / "sync.json"
    mf.write_mcap(raw / "px" / "good.mcap", mf.build_session(8.0))
    args = ["--params", str(params_yaml), "sync", str(raw), str(out), "--report", str(rep),
            "--quiet"]
    assert main(args) == 0
    assert (out / "px" / "s1.parquet").is_file()
    assert json.loads(rep.read_text())["ok"] == 1
    capsys.readouterr()
    bad = raw / "px" / "zz_bad.mcap"
    bad.write_bytes(b"\x00" * 100)
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "error" in err and str(bad) in err
    assert json.loads(rep.read_text())["skipped"] == 1


def test_a_tolerance_below_the_frame_age_is_reported_and_warned(real_params, tmp_path, capsys):
    """Frames stamped 10 ms after each tick and a tolerance of 0.2 s: every tick's newest
    earlier frame is 240 ms old, so no tick gets depth; sync says how many, by key."""
    mf.write_mcap(tmp_path / "raw" / "px" / "late.mcap", mf.build_session(6.0, depth="16UC1"))
    data = real_params.model_dump(mode="json")
    data["ingest"].update(ingest(real_params, tmp_path, depth_tolerance_s=0.2).model_dump(
        mode="json"))
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["--params", str(path), "sync", "--quiet"]) == 0
    report = json.loads((tmp_path / "reports" / "sync.json").read_text())
    assert report["ticks_without_depth"] == report["ticks"] > 0
    assert report["sessions"][0]["depth"]["ticks_without_frame"] == report["ticks"]
    err = capsys.readouterr().err
    assert f"warning: {report['ticks']} of {report['ticks']} ticks have no depth" in err
    assert "ingest.depth_tolerance_s = 0.2" in err
