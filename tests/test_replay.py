"""``hapticguide predict``: a simulated recording replayed through a model, end to end.

Uses the tiny simulated sessions of ``conftest.tiny_run`` (real MCAP files as the recorder
writes them) and ``conftest.tiny_rh_model``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from hapticguide import cli
from hapticguide.config import Params
from hapticguide.evaluation.uncertainty import chi2_2
from hapticguide.serving.predictor import Prediction
from hapticguide.serving.replay import (
    ELLIPSE_LEVEL,
    TOPICS,
    UNCERTAINTY_TOPIC,
    ReplayError,
    run_predict,
    uncertainty_msg,
)


@pytest.fixture(scope="module")
def recording(tiny_run) -> tuple[Params, Path]:
    params, results = tiny_run
    return params, Path(results[0].path)


@pytest.fixture(scope="module")
def model(tiny_rh_model: Path) -> Path:
    return tiny_rh_model


@pytest.fixture(scope="module")
def gaussian_model(model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The R+H model of ``model`` given a Gaussian head (random weights, same normalizer)."""
    import torch

    from hapticguide.models.gru import ResidualGRU, load_gru, save_gru

    _, config, norm = load_gru(model)
    torch.manual_seed(1)
    out = tmp_path_factory.mktemp("gauss") / "gauss_rh.pt"
    save_gru(out, ResidualGRU(5, 5, 16, gaussian=True), replace(config, gaussian=True), norm,
             {})
    return out


def topic_counts(path: Path) -> Counter:
    with path.open("rb") as fh:
        stats = make_reader(fh).get_summary()
    return Counter({stats.channels[c].topic: n
                    for c, n in stats.statistics.channel_message_counts.items()})


def test_predict_writes_mcap_png_and_video(recording, model: Path, tmp_path: Path) -> None:
    params, path = recording
    out = tmp_path / "replay.mcap"
    s = run_predict(path, model, out, params.ingest, png=tmp_path / "r.png",
                    video=tmp_path / "r.mp4")
    assert s["predicted"] > 0 and s["input_copy"] == "complete"
    assert s["ticks"] == s["predicted"] + s["filling_history"] + s["no_recorded_future"] + \
        sum(s["rejected"].values())
    assert set(s["metrics"]) == {"MDE", "FDE", "MAE", "FAE"}

    counts, original = topic_counts(out), topic_counts(path)
    for topic, n in original.items():  # the recording, copied unchanged
        assert counts[topic] == n
    for topic in TOPICS:
        assert counts[topic] == (s["ticks"] if topic == "/hapticguide/tf" else s["predicted"])

    # the paths decode with the standard ROS 2 decoder and hold 12 future poses each
    with out.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        msgs = list(reader.iter_decoded_messages(topics=["/hapticguide/prediction",
                                                         "/hapticguide/actual"]))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    pred = [m.decoded_message for m in msgs if m.channel.topic == "/hapticguide/prediction"]
    true = [m.decoded_message for m in msgs if m.channel.topic == "/hapticguide/actual"]
    assert all(len(p.poses) == 12 and p.header.frame_id == "world" for p in pred)
    de = [np.hypot(a.pose.position.x - b.pose.position.x, a.pose.position.y - b.pose.position.y)
          for p, t in zip(pred, true, strict=True) for a, b in zip(p.poses, t.poses, strict=True)]
    assert np.mean(de) == pytest.approx(s["metrics"]["MDE"], rel=1e-9)
    assert meta["hapticguide_predict"]["predicted"] == str(s["predicted"])

    assert cv2.imread(str(tmp_path / "r.png")) is not None
    video = cv2.VideoCapture(str(tmp_path / "r.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == s["ticks"]


def test_truncated_recording_is_replayed_and_reported(recording, model: Path,
                                                      tmp_path: Path) -> None:
    params, path = recording
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.9)])  # the last ~1 s lost
    s = run_predict(cut, model, tmp_path / "out.mcap",
                    params.ingest.model_copy(update={"min_ticks": 10}))
    assert s["sync_status"] == "salvaged" and "truncated" in s["sync_reason"]
    assert s["input_copy"].startswith("input copied up to byte")
    assert s["predicted"] > 0


def test_missing_modality_and_bad_files_are_refused(recording, model: Path,
                                                    tmp_path: Path) -> None:
    params, path = recording
    no_haptic = params.ingest.model_copy(
        update={"topics": params.ingest.topics.model_copy(update={"haptic": None})})
    with pytest.raises(ReplayError, match="reads haptic, but the recording has no haptic"):
        run_predict(path, model, tmp_path / "o.mcap", no_haptic)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    with pytest.raises(ReplayError, match=r"junk\.mcap: cannot be synchronized"):
        run_predict(junk, model, tmp_path / "o.mcap", params.ingest)
    assert not (tmp_path / "o.mcap").exists()


def test_cli_predict_and_export(recording, model: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture, monkeypatch) -> None:
    params, path = recording
    cfg = tmp_path / "params.yaml"
    import yaml

    cfg.write_text(yaml.safe_dump(params.model_dump(mode="json")))
    out = tmp_path / "o.mcap"
    assert cli.main(["--params", str(cfg), "predict", str(path), "--model", str(model),
                     "--out", str(out), "--no-video"]) == 0
    printed = capsys.readouterr().out
    assert "predicted" in printed and out.exists() and out.with_suffix(".png").exists()
    assert not out.with_suffix(".mp4").exists()
    assert cli.main(["--params", str(cfg), "predict", str(path), "--model",
                     str(tmp_path / "none.pt"), "--out", str(out)]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert cli.main(["export", str(model), "--out", str(tmp_path / "m.pt2")]) == 0
    assert (tmp_path / "m.pt2").exists()


def test_depth_variant_encodes_each_tick_with_the_vae(recording, tiny_rd_model,
                                                     tmp_path: Path) -> None:
    """R+D: the tick's frame goes through the fold's VAE; refused without one."""
    (params, path), (ckpt, vae_path) = recording, tiny_rd_model
    with pytest.raises(ValueError, match="VAE checkpoint"):
        run_predict(path, ckpt, tmp_path / "o.mcap", params.ingest)
    s = run_predict(path, ckpt, tmp_path / "o.mcap", params.ingest, vae=vae_path)
    assert s["predicted"] > 0
    assert s["ticks"] == s["predicted"] + s["filling_history"] + s["no_recorded_future"] + \
        sum(s["rejected"].values())


def test_uncertainty_markers_draw_each_ticks_ellipse() -> None:
    """One closed line strip per predicted tick, centred on the predicted position, whose
    points give back the covariance (uniform angles: their covariance is χ²₂(p) / 2 Σ)."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(12, 2, 2)) * 0.05
    cov = a @ a.transpose(0, 2, 1) + 1e-4 * np.eye(2)
    world = np.c_[rng.normal(size=(12, 2)), np.zeros(12)]
    p = Prediction(t_ns=10**9, future_t_ns=10**9 + 250_000_000 * np.arange(1, 13),
                   robot_frame=world, world=world, cov=cov, yaw_sd=np.ones(12))
    markers = uncertainty_msg(p, 250_000_000)["markers"]
    assert [m["id"] for m in markers] == list(range(12))
    for m, mean, c in zip(markers, world, cov, strict=True):
        ring = np.array([[q["x"], q["y"]] for q in m["points"]])
        assert m["type"] == 4 and m["header"]["frame_id"] == "world"
        np.testing.assert_array_equal(ring[0], ring[-1])
        np.testing.assert_allclose(ring[:-1].mean(0), mean[:2], atol=1e-12)
        np.testing.assert_allclose(np.cov(ring[:-1].T, bias=True) * 2 / chi2_2(ELLIPSE_LEVEL),
                                   c, atol=1e-12)
        assert m["lifetime"] == {"sec": 0, "nanosec": 250_000_000}


def test_a_gaussian_model_writes_its_uncertainty(recording, model: Path, gaussian_model: Path,
                                                 tmp_path: Path) -> None:
    """A Gaussian-head model adds the ellipses (decodable with the standard ROS 2 decoder,
    centred on the predicted path); a point model writes none and is refused where the
    uncertainty is required."""
    params, path = recording
    out = tmp_path / "gauss.mcap"
    s = run_predict(path, gaussian_model, out, params.ingest, uncertainty=True,
                    png=tmp_path / "gauss.png")
    assert topic_counts(out)[UNCERTAINTY_TOPIC] == s["predicted"] > 0
    assert cv2.imread(str(tmp_path / "gauss.png")) is not None  # with the ellipses
    with out.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        msgs = list(reader.iter_decoded_messages(topics=["/hapticguide/prediction",
                                                         UNCERTAINTY_TOPIC]))
    paths = [m.decoded_message for m in msgs if m.channel.topic == "/hapticguide/prediction"]
    rings = [m for m in msgs if m.channel.topic == UNCERTAINTY_TOPIC]
    assert rings[0].schema.name == "visualization_msgs/msg/MarkerArray"
    for path_msg, ring_msg in zip(paths, rings, strict=True):
        markers = ring_msg.decoded_message.markers
        assert len(markers) == 12
        for pose, marker in zip(path_msg.poses, markers, strict=True):
            xy = np.array([[q.x, q.y] for q in marker.points[:-1]])
            np.testing.assert_allclose(xy.mean(0), [pose.pose.position.x,
                                                    pose.pose.position.y], atol=1e-9)
            assert (marker.header.stamp.sec, marker.header.stamp.nanosec) == (
                pose.header.stamp.sec, pose.header.stamp.nanosec)
    run_predict(path, model, tmp_path / "point.mcap", params.ingest)
    assert UNCERTAINTY_TOPIC not in topic_counts(tmp_path / "point.mcap")
    with pytest.raises(ReplayError, match=r"rh\.pt: a point model \(no Gaussian head\)"):
        run_predict(path, model, tmp_path / "never.mcap", params.ingest, uncertainty=True)
    assert not (tmp_path / "never.mcap").exists()
