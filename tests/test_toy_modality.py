"""A new input stream is one registry declaration: a toy IMU, end to end.

The toy modality ``X`` (topic-map key ``imu``, ``geometry_msgs/Vector3Stamped``, features
``w_x, w_y``) is declared with :func:`hapticguide.registry.registered` and nothing else of
the package changes: its MCAP topic is synced onto the ticks, cut into windows, normalized
on the training sessions, read by the variant ``RX`` in one stack with ``R``, and scored
in the report's tables beside the delayed-robot baseline.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import mcap_factory
import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap_factory import T0_NS, Entry, build_session, write_mcap

from hapticguide import registry
from hapticguide.config import Params, TopicMap
from hapticguide.data.folds import get_fold, load_folds, make_folds, write_folds
from hapticguide.data.normalize import MinMaxNormalizer, norm_path
from hapticguide.data.windows import (
    build_windows,
    load_windows,
    sessions_with_windows,
    window_arrays,
)
from hapticguide.models.gru import load_gru
from hapticguide.pipeline import tracking
from hapticguide.pipeline.baselines import run_baselines
from hapticguide.pipeline.report import run_report
from hapticguide.pipeline.sync import run_sync
from hapticguide.pipeline.train import run_train_stage
from hapticguide.pipeline.windows import write_normalizers

IMU = registry.Modality(letter="X", key="imu", label="imu",
                        message_types={"geometry_msgs/msg/Vector3Stamped": (0, 1)},
                        features=("w_x", "w_y"))
SESSIONS = {"p01": ("s1", "s2", "s3"), "p02": ("s1", "s2", "s3")}


def imu_truth(t: np.ndarray) -> np.ndarray:
    """The toy signal (rad/s), a smooth function of time to check interpolation."""
    return np.stack([0.1 * np.sin(0.7 * t), 0.05 + 0.02 * np.cos(0.3 * t)], axis=-1)


@pytest.fixture(scope="module")
def toy(real_params: Params) -> Iterator[registry.Modality]:
    """The toy declared for this module (``params.yaml`` is read before: it has no ``imu``)."""
    with registry.registered(IMU) as m, pytest.MonkeyPatch.context() as mp:
        # the factory writes the toy topic like its own streams
        mp.setitem(mcap_factory.TYPES, "imu", "geometry_msgs/msg/Vector3Stamped")
        mp.setitem(mcap_factory.TOPICS, "imu", "/imu")
        message = mcap_factory._message

        def toy_message(stream: str, e: Entry, encoding: str | None) -> dict:
            if stream != "imu":
                return message(stream, e, encoding)
            return {"header": {"stamp": {"sec": e.stamp_ns // 10**9,
                                         "nanosec": e.stamp_ns % 10**9}, "frame_id": "imu"},
                    "vector": {"x": float(e.values[0]), "y": float(e.values[1]), "z": 0.0}}

        mp.setattr(mcap_factory, "_message", toy_message)
        yield m


@pytest.fixture(scope="module")
def toy_params(toy, real_params: Params, tmp_path_factory: pytest.TempPathFactory) -> Params:
    """Six recorded sessions with an IMU (no haptic, no depth), params pointing at them."""
    root = tmp_path_factory.mktemp("toy")
    for participant, sessions in SESSIONS.items():
        for session in sessions:
            s = build_session(16.0, haptic_hz=None, participant=participant, session=session)
            t = np.arange(0.002, 16.0, 1 / 50)  # a 50 Hz IMU
            s.entries += [Entry("imu", T0_NS + round(x * 1e9), T0_NS + round(x * 1e9) + 500,
                                tuple(v)) for x, v in zip(t, imu_truth(t), strict=True)]
            s.entries.sort(key=lambda e: e.log_ns)
            write_mcap(root / "raw" / participant / f"{session}.mcap", s)
    topics = {**real_params.ingest.topics.model_dump(), "haptic": None, "depth": None,
              "imu": "/imu"}
    ingest = real_params.ingest.model_copy(update={
        "raw_dir": str(root / "raw"), "out_dir": str(root / "synced"),
        "report": str(root / "sync.json"), "workers": 1,
        "topics": TopicMap.model_validate(topics)})
    groups = dict.fromkeys(registry.groups(), 0.0)
    return real_params.model_copy(update={
        "ingest": ingest,
        "windows": real_params.windows.model_copy(update={
            "synced_dir": str(root / "synced"), "out_dir": str(root / "windows")}),
        "folds": real_params.folds.model_copy(update={
            "seen_folds": 2, "out": str(root / "folds.json"), "norm_dir": str(root / "norm")}),
        "train": real_params.train.model_copy(update={
            "modalities": ["R", "RX"], "max_epochs": 2, "patience": 2, "seeds": 1,
            "hidden": 8, "threads": 1, "device": "cpu", "input_dropout": groups,
            "input_noise": groups, "models_dir": str(root / "models"),
            "predictions_dir": str(root / "pred"), "report_dir": str(root / "training")}),
        "calibration": real_params.calibration.model_copy(update={
            "report_json": str(root / "no_calibration.json")}),
        "tracking": real_params.tracking.model_copy(update={
            "journal_dir": str(root / "tracking")}),
    })


def test_the_registry_names_the_toy_variants(toy) -> None:
    assert registry.groups() == ("P", "H", "D", "X")
    assert [v.name for v in registry.variants()][:5] == ["R", "RH", "RD", "RHD", "RX"]
    assert registry.variant("RX").groups == ("P", "X")
    assert registry.variant("RHX").label == "R+H+X"
    with pytest.raises(ValueError, match="RX"):  # the error lists the valid names
        registry.variant("RXH")  # letters in declaration order only
    with pytest.raises(ValueError, match="clashes"), registry.registered(IMU):
        pass


def test_a_toy_modality_flows_from_mcap_to_a_report_row(
        toy_params: Params, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from mlflow.tracking import MlflowClient

    params = toy_params
    # sync: the topic is decoded and interpolated onto the ticks like haptic
    report = run_sync(params.ingest, progress=False)
    assert [e["status"] for e in report["sessions"]] == ["ok"] * 6
    assert all(e["modalities"]["imu"] for e in report["sessions"])
    synced = pq.read_table(Path(params.ingest.out_dir) / "p01" / "s1.parquet")
    t = (synced["t_ns"].to_numpy() - T0_NS) / 1e9
    got = np.stack([synced["w_x"].to_numpy(), synced["w_y"].to_numpy()], -1)
    np.testing.assert_allclose(got, imu_truth(t), atol=2e-4)  # linear between 50 Hz samples

    # windows and the fold normalizers carry the toy group
    summary = build_windows(params)
    assert summary["total_windows"] > 0
    folds = make_folds(sessions_with_windows(summary), params)
    write_folds(folds, params.folds.out)
    write_normalizers(params, folds, load_windows(params.windows.out_dir))
    wa = window_arrays(load_windows(params.windows.out_dir))
    assert wa.present["X"].all() and not wa.present["H"].any()
    fold = get_fold(load_folds(params.folds.out), "seen", 0)
    norm = MinMaxNormalizer.load(norm_path(params.folds.norm_dir, "seen", fold.fold))
    train = wa.vectors["X"][wa.in_sessions(fold.train)][:, : wa.obs_steps]
    np.testing.assert_array_equal(norm.min["X"], train.min(axis=(0, 1)))
    np.testing.assert_array_equal(norm.max["X"], train.max(axis=(0, 1)))

    # training: R and R+X in one stack, the toy's columns in R+X's state
    uri = f"sqlite:///{tmp_path}/m.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    MlflowClient(tracking_uri=uri).create_experiment(
        tracking.EXPERIMENT, artifact_location=(tmp_path / "mlruns").as_uri())
    monkeypatch.setattr("hapticguide.pipeline.gru_models.log_gru_model", lambda *a: None)
    # outside the DVC project: dvc.yaml has no stage of the toy variant, so its runs are
    # identified by all their params (as the package used on its own)
    monkeypatch.chdir(tmp_path)
    out = run_train_stage(params, "seen", progress=False)
    assert {v for v, _, _ in out} == {"R", "RX", "gauss_R", "gauss_RX"}
    _, config, _ = load_gru(Path(params.train.models_dir) / "seen-RX" / "fold-0-seed-1.pt")
    assert config.groups == ("P", "X") and config.n_state == 5

    # the report scores it beside the baseline
    run_baselines(params, "seen", methods=["delayed_robot"], track=False)
    run_report(params, tmp_path / "reports", track=False, trajectories=False)
    table = (tmp_path / "reports" / "table1.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| R+X "))
    assert len([c for c in row.split("|") if c.strip()]) >= 5, row
    # and its Gaussian head beside its point model's residual Gaussian
    spread = (tmp_path / "reports" / "uncertainty.md").read_text()
    assert "| R+X Gaussian |" in spread and "R+X Gaussian vs R+X, NLL" in spread
