"""Baselines: the three predictors on hand-made windows, and the baselines stage end to end."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_windows import HIST, OBS, PRED, synced_table, write_session

from hapticguide.config import FoldParams, Params
from hapticguide.data.folds import Fold, get_fold, load_folds, make_folds, write_folds
from hapticguide.data.predictions import prediction_path, read_predictions
from hapticguide.data.windows import (
    WindowArrays,
    build_windows,
    evaluation_windows,
    load_windows,
    session_windows,
    sessions_with_windows,
    test_windows,
    window_arrays,
    windows_table,
)
from hapticguide.evaluation import baselines as bl
from hapticguide.evaluation.metrics import summarize
from hapticguide.geometry import compose, wrap_angle
from hapticguide.pipeline.baselines import run_baselines
from hapticguide.pipeline.evaluate import run_evaluate

MAX_DELAY = OBS - 1 + HIST  # 11


def curvy_path(n: int, seed: int) -> np.ndarray:
    """A smooth robot path (n ticks at 4 Hz) that never stops: (x, y, yaw)."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.08, n)) + rng.uniform(-np.pi, np.pi)
    speed = rng.uniform(0.25, 0.5) + 0.05 * np.sin(np.arange(n) / 7.0)
    xy = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw)]) * speed[:, None] / 4, axis=0)
    return np.column_stack([xy, wrap_angle(yaw)])


def retracing(n: int, delay: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Robot and a person who is exactly where (and as) the robot was ``delay`` ticks ago."""
    full = curvy_path(n + delay, seed)
    return full[delay:], full[:n]


def arrays(robot: np.ndarray, human: np.ndarray, name: str = "s") -> WindowArrays:
    sw = session_windows(synced_table("p", name, robot, human), OBS, PRED, HIST)
    return window_arrays(windows_table([sw], OBS, PRED, HIST, 4.0))


# --- predictors ----------------------------------------------------------------------------


@pytest.mark.parametrize("k", [0, 3, 6, 9, MAX_DELAY])
def test_fit_delay_recovers_a_known_delay(k: int) -> None:
    sessions = [retracing(60, k, seed) for seed in range(3)]
    n, curve = bl.fit_delay([r for r, _ in sessions], [h for _, h in sessions], MAX_DELAY)
    assert n == k and curve[k] == pytest.approx(0.0, abs=1e-12)
    wa = arrays(*sessions[0])
    n, curve = bl.fit_delay_windows(wa, MAX_DELAY)
    assert n == k and curve[k] == pytest.approx(0.0, abs=1e-12)
    assert min(v for d, v in curve.items() if d != k) > 0.01
    pred = bl.predict_delayed_robot(wa, n)
    assert pred.shape == (len(wa), PRED, 3)
    np.testing.assert_allclose(pred, wa.human_world[:, OBS:], atol=1e-9)


def test_delay_beyond_the_window_history_raises() -> None:
    wa = arrays(*retracing(40, 2, 0))
    with pytest.raises(ValueError, match=r"max_delay_steps = 12 is outside 0\.\.11"):
        bl.fit_delay_windows(wa, MAX_DELAY + 1)
    with pytest.raises(ValueError, match="delay n=12"):
        bl.predict_delayed_robot(wa, MAX_DELAY + 1)


@pytest.mark.parametrize("heading", [0.0, 2.9, -2.0])
def test_const_velocity_is_exact_on_a_straight_constant_speed_walk(heading: float) -> None:
    robot = curvy_path(40, 1)  # the robot does anything: the person ignores it
    s = 0.35 / 4 * np.arange(40)
    human = np.column_stack([1 + s * np.cos(heading), 2 + s * np.sin(heading),
                             np.full(40, heading)])
    wa = arrays(robot, human)
    np.testing.assert_allclose(bl.predict_const_velocity(wa), wa.human_world[:, OBS:],
                               atol=1e-9)


def test_const_velocity_extrapolates_the_yaw_rate_across_pi() -> None:
    robot = curvy_path(40, 2)
    yaw = wrap_angle(2.6 + 0.1 * np.arange(40))  # turning in place through +-pi
    human = np.column_stack([np.ones(40), np.ones(40), yaw])
    wa = arrays(robot, human)
    pred = bl.predict_const_velocity(wa)
    err = wrap_angle(pred[..., 2] - wa.human_world[:, OBS:, 2])
    np.testing.assert_allclose(err, 0.0, atol=1e-9)
    assert (np.abs(pred[..., 2]) <= np.pi).all()


def test_const_relative_is_exact_when_rigidly_attached() -> None:
    robot = curvy_path(50, 3)
    human = compose(robot, np.array([-0.6, 0.15, 0.2]))
    wa = arrays(robot, human)
    pred = bl.predict_const_relative(wa)
    np.testing.assert_allclose(pred, wa.human_world[:, OBS:], atol=1e-9)
    # it is the delayed-robot baseline with n = 0
    np.testing.assert_allclose(bl.predict_delayed_robot(wa, 0), pred, atol=1e-12)
    assert summarize(bl.predict_const_velocity(wa), wa.human_world[:, OBS:])["MDE"] > 0.01


def test_predict_by_name() -> None:
    wa = arrays(*retracing(40, 4, 5))
    for m in bl.METHODS:
        fitted = bl.fit_baseline(m, wa, MAX_DELAY)
        assert bl.predict_baseline(m, wa, fitted).shape == (len(wa), PRED, 3)
    with pytest.raises(ValueError, match="unknown baseline"):
        bl.fit_baseline("oracle", wa, MAX_DELAY)
    with pytest.raises(ValueError, match="fitted delay"):
        bl.predict_baseline("delayed_robot", wa, {})


# --- the stage -----------------------------------------------------------------------------

DELAY = {"p01": 9, "p02": 6}  # every session of a participant retraces with its delay


@pytest.fixture
def stage_params(real_params: Params, tmp_path: Path,
                 monkeypatch: pytest.MonkeyPatch) -> Params:
    """Two participants x 3 sessions of retracing walks, windows + folds built in tmp_path."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/m.db")
    for i, (p, d) in enumerate(DELAY.items()):
        for s in range(3):
            robot, human = retracing(45, d, 10 * i + s)
            write_session(tmp_path / "synced", synced_table(p, f"s{s:03d}", robot, human))
    wp = real_params.windows.model_copy(update={
        "synced_dir": str(tmp_path / "synced"), "out_dir": str(tmp_path / "windows")})
    fp = FoldParams(seed=7, seen_folds=2, val_fraction=0.15, out=str(tmp_path / "folds.json"),
                    norm_dir=str(tmp_path / "norm"))
    summary = build_windows(wp)
    write_folds(make_folds(sessions_with_windows(summary), fp), fp.out)
    return real_params.model_copy(update={
        "windows": wp, "folds": fp,
        "train": real_params.train.model_copy(update={"predictions_dir":
                                                      str(tmp_path / "pred")}),
        "tracking": real_params.tracking.model_copy(update={"journal_dir":
                                                            str(tmp_path / "tracking")})})


def _fold_runs(protocol: str):
    import mlflow

    return mlflow.search_runs(experiment_names=["hapticguide"], filter_string=(
        f"tags.role = 'fold' and tags.kind = 'baseline' and tags.protocol = '{protocol}'"))


def test_stage_fits_on_train_writes_files_and_evaluate_logs_their_metrics(
        stage_params: Params, tmp_path: Path) -> None:
    import mlflow

    root = Path(stage_params.train.predictions_dir)
    out = run_baselines(stage_params, "unseen")
    folds = load_folds(stage_params.folds.out)
    # unseen fold 0 holds out p01 (delay 9) and trains on p02 (delay 6), and vice versa
    assert get_fold(folds, "unseen", 0).participant == "p01"
    assert out["folds"][0]["n"] == 6 and out["folds"][1]["n"] == 9
    assert out["folds"][0]["delay_distance_m"] == pytest.approx(0.0, abs=1e-12)

    runs = _fold_runs("unseen")
    assert len(runs) == 2 * len(bl.METHODS)
    wa = window_arrays(load_windows(stage_params.windows.out_dir))
    for method in bl.METHODS:
        for k in (0, 1):
            fold = get_fold(folds, "unseen", k)
            p = read_predictions(prediction_path(root, "unseen", method, k))
            assert (p.protocol, p.fold, p.method) == ("unseen", k, method)
            test = test_windows(wa, fold)  # every test window, nothing else
            assert len(p.start_t_ns) == len(test) > 0
            assert set(np.char.add(np.char.add(p.participant, "/"), p.session)) == \
                set(fold.test)
            np.testing.assert_array_equal(p.true, test.human_world[:, OBS:])
            np.testing.assert_array_equal(p.t_ns, test.t_ns[:, OBS:])
            row = runs[(runs["tags.modality"] == method) & (runs["tags.fold"] == str(k))]
            assert len(row) == 1
            assert row["tags.predictions"].iloc[0] == \
                prediction_path(root, "unseen", method, k).as_posix()
            assert "metrics.test_MDE" not in row or row["metrics.test_MDE"].isna().all()
            if method == "delayed_robot":
                assert row["params.n"].iloc[0] == str(out["folds"][k]["n"])
                assert row["params.train_sessions"].iloc[0] == str(len(fold.train))
    # the evaluate stage puts each file's metrics on the run that wrote it
    account = run_evaluate(stage_params, progress=False)
    assert account["files"] == account["runs_updated"] == 2 * len(bl.METHODS)
    assert account["parents_updated"] == len(bl.METHODS) and not account["without_run"]
    runs = _fold_runs("unseen")
    for method in bl.METHODS:
        for k in (0, 1):
            p = read_predictions(prediction_path(root, "unseen", method, k))
            row = runs[(runs["tags.modality"] == method) & (runs["tags.fold"] == str(k))]
            for key, v in summarize(p.pred, p.true).items():
                assert row[f"metrics.test_{key}"].iloc[0] == pytest.approx(v, rel=1e-12)
    # delayed robot with the test participant's own delay would be exact; with n from the
    # other participant it is not: the test sessions did not leak into the fit
    delayed = [summarize(p.pred, p.true)["MDE"] for p in
               (read_predictions(prediction_path(root, "unseen", "delayed_robot", k))
                for k in (0, 1))]
    assert delayed[0] > 0.01
    parents = mlflow.search_runs(experiment_names=["hapticguide"],
                                 filter_string="tags.role = 'parent'")
    assert len(parents) == len(bl.METHODS)
    mean = parents.set_index("tags.modality")["metrics.test_MDE_mean"]
    assert mean["delayed_robot"] == pytest.approx(np.mean(delayed))


def test_stage_rerun_keeps_one_parent_and_removes_stale_folds(stage_params: Params,
                                                              tmp_path: Path) -> None:
    import mlflow

    root = Path(stage_params.train.predictions_dir)
    run_baselines(stage_params, "seen", methods=["delayed_robot", "const_relative"])
    stale = prediction_path(root, "seen", "delayed_robot", 7)  # from an older folds.json
    stale.write_bytes(prediction_path(root, "seen", "delayed_robot", 0).read_bytes())
    leftover = stale.with_name("fold-3.parquet.tmp")
    leftover.write_bytes(b"half a file")
    out = run_baselines(stage_params, "seen", methods=["delayed_robot", "const_relative"])
    assert not stale.exists() and not leftover.exists()
    assert set(out["removed"]) == {str(stale), str(leftover)}
    assert sorted(p.name for p in (root / "seen" / "delayed_robot").iterdir()) == \
        ["fold-0.parquet", "fold-1.parquet"]
    parents = mlflow.search_runs(experiment_names=["hapticguide"],
                                 filter_string="tags.role = 'parent'")
    assert sorted(parents["tags.modality"]) == ["const_relative", "delayed_robot"]
    # an identical rerun finds its runs in the store (its journal's) and makes none
    assert len(_fold_runs("seen")) == 2 * 2  # 2 methods x 2 folds
    run_evaluate(stage_params, progress=False)
    parent = mlflow.get_run(out["parents"]["delayed_robot"]).data.metrics
    assert {"test_MDE_mean", "test_MDE_std"} <= set(parent) and parent["folds"] == 2


def test_stage_rejects_a_delay_range_the_windows_cannot_hold(stage_params: Params) -> None:
    params = stage_params.model_copy(update={"baselines": stage_params.baselines.model_copy(
        update={"max_delay_steps": MAX_DELAY + 1})})
    with pytest.raises(ValueError, match="robot_history_steps"):
        run_baselines(params, "seen", track=False)
    with pytest.raises(ValueError, match="unknown protocol"):
        run_baselines(stage_params, "both", track=False)


def test_evaluation_windows_is_the_test_sessions_mask() -> None:
    wa = arrays(*retracing(40, 2, 0), name="s000")
    fold = Fold("seen", 0, "seen-0", None, train=(), val=(), test=("p/s000",))
    mask = evaluation_windows(wa, fold)
    assert mask.dtype == bool and mask.all()
    assert len(test_windows(wa, fold)) == len(wa)
    assert not evaluation_windows(wa, replace(fold, test=("p/other",))).any()


def test_evaluate_accounts_for_files_no_current_run_wrote(stage_params: Params,
                                                          tmp_path: Path) -> None:
    """A file whose run is absent (written untracked) or stale (the stage's params changed
    since) is listed with the reason, never scored onto a wrong run or dropped silently."""
    run_baselines(stage_params, "seen", methods=["const_relative"], track=False)
    account = run_evaluate(stage_params, progress=False)
    assert account["files"] == 2 and account["runs_updated"] == 0
    assert sorted(account["without_run"]) == sorted(
        str(prediction_path(stage_params.train.predictions_dir, "seen", "const_relative", k))
        for k in (0, 1))
    assert all("no fold run" in why for why in account["without_run"].values())
    run_baselines(stage_params, "seen", methods=["const_relative"])
    assert run_evaluate(stage_params, progress=False)["runs_updated"] == 2
    # scored once: a second pass finds the same file and scoring code on the run
    again = run_evaluate(stage_params, progress=False)
    assert again["runs_updated"] == 0 and again["runs_current"] == 2
    # another delay range: the stage's identity changes, so its earlier runs are not current
    changed = stage_params.model_copy(update={"baselines": stage_params.baselines.model_copy(
        update={"max_delay_steps": stage_params.baselines.max_delay_steps - 1})})
    assert run_evaluate(changed, progress=False)["runs_updated"] == 0
