"""LiveSync: a recording fed message by message gives the sync stage's ticks."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hapticguide import registry
from hapticguide.config import Params, TopicMap
from hapticguide.data.ingest.streams import pose_xyyaw, read_streams
from hapticguide.data.normalize import MinMaxNormalizer
from hapticguide.models.gru import load_gru, save_gru
from hapticguide.registry import Modality
from hapticguide.serving.live_sync import LiveSync
from hapticguide.serving.predictor import Predictor
from hapticguide.serving.replay import replay, synced_ticks, ticks_of
from hapticguide.serving.ticks import Tick
from hapticguide.sim.simulate import simulate_session


def messages(path: Path, params: Params) -> list[tuple[int, str, int, np.ndarray]]:
    """``(file position, stream, stamp, value)`` of every sample, in file (arrival) order."""
    ip = params.ingest
    ss = read_streams(path, ip.topics.model_dump(), ip.time_source, tuple(ip.depth_size))
    out = []
    for name, s in ss.streams.items():
        values = pose_xyyaw(s) if name in ("robot_pose", "human_pose") else s.values
        out += [(int(q), name, int(t), v) for q, t, v in zip(s.seq, s.t_ns, values, strict=True)]
    return sorted(out, key=lambda m: m[0])


def assert_same_tick(a: Tick, b: Tick) -> None:
    assert a.t_ns == b.t_ns
    assert a.vectors.keys() == b.vectors.keys()
    for f, x, y in [*((f, getattr(a, f), getattr(b, f)) for f in ("robot", "human", "wheels",
                                                                  "frame")),
                    *((k, a.vectors[k], b.vectors[k]) for k in a.vectors)]:
        assert (x is None) == (y is None), f
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=f)


@pytest.fixture(scope="module")
def recording(tiny_run) -> tuple[Params, Path]:
    """A session of the tiny profile: depth camera triggered at the ticks."""
    params, results = tiny_run
    return params, Path(results[1].path)


@pytest.fixture(scope="module")
def free_running(tiny_params: Params, tmp_path_factory) -> tuple[Params, Path]:
    """The same session recorded with a free-running depth camera (random phase)."""
    sensors = tiny_params.sim.sensors.model_copy(update={"depth_camera": "free"})
    sim = tiny_params.sim.model_copy(update={
        "sensors": sensors, "out_dir": str(tmp_path_factory.mktemp("free"))})
    params = tiny_params.model_copy(update={"sim": sim})
    return params, Path(simulate_session(params, sim.participants[0], 1, 1).path)


@pytest.mark.parametrize("camera", ["recording", "free_running"])
def test_message_by_message_equals_the_sync_stage(camera, request) -> None:
    params, path = request.getfixturevalue(camera)
    live = LiveSync(params.ingest)
    got = [t for _, name, t_ns, v in messages(path, params) for t in live.add(name, t_ns, v)]
    ref = ticks_of(synced_ticks(path, params.ingest)[1])
    # the last ticks of the recording may be final only once later samples would arrive ...
    assert len(ref) - 3 <= len(got) <= len(ref)
    assert sum(t.frame is not None for t in ref) > 0.9 * len(ref)
    got += live.finish()  # ... or the stream is declared over
    assert len(got) == len(ref)
    for a, b in zip(got, ref, strict=True):
        assert_same_tick(a, b)
    assert not live.dropped and live.clock_jumps == 0


def test_a_tick_never_waits_for_a_later_depth_frame(recording) -> None:
    """Triggered camera: each tick is emitted with its own frame, before the next frame
    (stamped a tick later) has arrived."""
    params, path = recording
    live = LiveSync(params.ingest)
    newest_depth = -1
    emitted = 0
    for _, name, t_ns, v in messages(path, params):
        if name == "depth":
            newest_depth = max(newest_depth, t_ns)
        for tick in live.add(name, t_ns, v):
            emitted += 1
            assert newest_depth <= tick.t_ns, "a frame stamped after the tick was waited for"
            assert tick.frame is not None
    assert emitted > 10


def test_bad_samples_are_dropped_and_counted(recording) -> None:
    params, _ = recording
    live = LiveSync(params.ingest)
    live.add("robot_pose", 1_000_000_000, np.array([0.0, 0.0, 0.0]))
    live.add("robot_pose", 1_000_000_000, np.array([0.0, 0.0, 0.0]))
    live.add("human_pose", 1_000_000_000, np.array([np.nan, 0.0, 0.0]))
    live.add("robot_pose", 1_000_000_000 - 10**10, np.array([0.0, 0.0, 0.0]))
    assert dict(live.dropped) == {"duplicate": 1, "non-finite": 1}
    assert live.clock_jumps == 1
    with pytest.raises(ValueError, match="unknown stream"):
        live.add("imu", 0, np.zeros(3))


def test_a_stalled_optional_stream_does_not_block_ticks(recording) -> None:
    """Haptic stops: ticks keep coming once the poses are max_gap past them, without H."""
    params, path = recording
    live = LiveSync(params.ingest)
    msgs = messages(path, params)
    stop = msgs[len(msgs) // 3][2]
    got = [t for _, name, t_ns, v in msgs if not (name == "haptic" and t_ns > stop)
           for t in live.add(name, t_ns, v)]
    late = [t for t in got if t.t_ns > stop + round(params.ingest.max_gap_s * 1e9)]
    assert late and all(t.vectors["H"] is None for t in late)
    assert got[-1].t_ns >= msgs[-1][2] - 2 * round(params.ingest.max_gap_s * 1e9)


# --- a modality declared at runtime ----------------------------------------------------------

IMU = Modality(letter="X", key="imu", label="imu",
               message_types={"geometry_msgs/msg/Vector3Stamped": (0, 1)},
               features=("w_x", "w_y"))


def test_a_registered_vector_modality_flows_through_live_sync_and_the_predictor(
        recording, tiny_rh_model: Path, tmp_path: Path) -> None:
    """A toy vector stream declared with ``registry.registered``, fed the haptic samples
    under its own topic (haptic unmapped), gives the ticks haptic gives, its values where
    haptic's were; a model reading ``("P", "X")`` then predicts what the same weights
    reading ``("P", "H")`` predict from haptic, and names the toy when a tick lacks it."""
    params, path = recording
    msgs = messages(path, params)
    live_h = LiveSync(params.ingest)
    ref = [t for _, name, t_ns, v in msgs for t in live_h.add(name, t_ns, v)] + live_h.finish()
    with registry.registered(IMU):
        topics = {**params.ingest.topics.model_dump(), "imu": "/imu", "haptic": None}
        ingest = params.ingest.model_copy(update={"topics": TopicMap.model_validate(topics)})
        live = LiveSync(ingest)
        got = [t for _, name, t_ns, v in msgs
               for t in live.add("imu" if name == "haptic" else name, t_ns, v)]
        got += live.finish()
        assert len(got) == len(ref) > 20
        assert sum(t.vectors["X"] is not None for t in got) > 0.9 * len(got)
        for a, b in zip(got, ref, strict=True):
            assert a.vectors["H"] is None
            assert_same_tick(Tick(**{**a.__dict__, "vectors": {"H": a.vectors["X"]}}), b)

        net, config, norm = load_gru(tiny_rh_model)  # the same weights, X scaled as H
        spec = norm.to_dict()
        spec["groups"]["X"] = {**spec["groups"]["H"], "features": list(IMU.features)}
        rx = save_gru(tmp_path / "rx.pt", net, replace(config, modality="RX", groups=("P", "X")),
                      MinMaxNormalizer.from_dict(spec), {})
        pr_x, pr_h = Predictor.load(rx), Predictor.load(tiny_rh_model)
        rec_x, acc_x = replay(pr_x, got)
        rec_h, acc_h = replay(pr_h, ref)
        assert acc_x == acc_h and len(rec_x) == len(rec_h) > 0
        for a, b in zip(rec_x, rec_h, strict=True):
            assert a["index"] == b["index"]
            np.testing.assert_array_equal(a["prediction"].world, b["prediction"].world)
        pr_x.push(Tick(**{**got[-1].__dict__, "vectors": {"H": None, "X": None}}))
        assert pr_x.rejected["missing imu"] == 1
    with pytest.raises(ValueError, match=r"state groups \['X'\], which no declared modality"):
        Predictor.load(rx)  # the toy is no longer declared: a clear error, not a KeyError
