"""GRU training stage: the residual GRU itself, its inputs, one fold end to end, the stage.

Tiny synthetic data (2 participants x 3 sessions of 40 ticks, a person following the robot
with a delay), hidden 8, 2 epochs: the whole file runs in a few seconds on CPU.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from figures import assert_drawn
from synthetic_sessions import (
    EPOCHS,
    GAP,
    HIDDEN,
    OBS,
    PRED,
    STEPS,
    T0,
    TICK_NS,
    build_dataset,
)
from torch import nn

from hapticguide.config import Params
from hapticguide.data.fold_inputs import fold_inputs, usable, window_latents
from hapticguide.data.folds import get_fold, iter_folds
from hapticguide.data.normalize import MinMaxNormalizer, norm_path
from hapticguide.data.predictions import prediction_path, read_predictions
from hapticguide.data.schema import latents_schema
from hapticguide.data.windows import (
    evaluation_windows,
    load_windows,
    window_arrays,
)
from hapticguide.evaluation.metrics import summarize
from hapticguide.evaluation.uncertainty import check_covariance
from hapticguide.io import latents_path
from hapticguide.models.fold_model import (
    checkpoint_path,
    model_seed,
    predict_gaussian,
    predict_world,
)
from hapticguide.models.gru import GRUConfig, PackedGRU, ResidualGRU, load_gru
from hapticguide.pipeline import tracking, train
from hapticguide.pipeline.evaluate import run_evaluate
from hapticguide.pipeline.stage_identity import dvc_md5
from hapticguide.serving.predictor import Predictor


@pytest.fixture(scope="module")
def dataset(real_params: Params, tmp_path_factory: pytest.TempPathFactory) -> Params:
    """The synthetic data set (:func:`synthetic_sessions.build_dataset`), built once."""
    return build_dataset(real_params, tmp_path_factory.mktemp("train_data"))


@pytest.fixture(scope="module")
def empty_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An MLflow SQLite store with its schema created once (migrating one costs seconds)."""
    from mlflow.tracking import MlflowClient

    path = tmp_path_factory.mktemp("mlflow") / "m.db"
    MlflowClient(tracking_uri=f"sqlite:///{path}").search_experiments()
    return path


@pytest.fixture
def params(dataset: Params, empty_store: Path, tmp_path: Path,
           monkeypatch: pytest.MonkeyPatch) -> Params:
    """Per-test outputs and MLflow store in tmp_path (artifacts too, not the repo's mlruns)."""
    from mlflow.tracking import MlflowClient

    shutil.copyfile(empty_store, tmp_path / "m.db")
    uri = f"sqlite:///{tmp_path}/m.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    MlflowClient(tracking_uri=uri).create_experiment(
        tracking.EXPERIMENT, artifact_location=(tmp_path / "mlruns").as_uri())
    tp = dataset.train.model_copy(update={"models_dir": str(tmp_path / "models"),
                                          "predictions_dir": str(tmp_path / "pred"),
                                          "report_dir": str(tmp_path / "training")})
    vp = dataset.vae.model_copy(update={"latents_dir": str(tmp_path / "latents")})
    tk = dataset.tracking.model_copy(update={"journal_dir": str(tmp_path / "tracking")})
    return dataset.model_copy(update={"train": tp, "vae": vp, "tracking": tk})


@pytest.fixture
def no_model_logging(monkeypatch: pytest.MonkeyPatch) -> None:
    """Skip the MLflow model artifact (slow); one end-to-end test keeps it."""
    monkeypatch.setattr("hapticguide.pipeline.gru_models.log_gru_model", lambda checkpoint: None)


def load(params: Params):
    from hapticguide.data.folds import load_folds

    return window_arrays(load_windows(params.windows.out_dir)), load_folds(params.folds.out)


def runs(filter_string: str):
    import mlflow

    mlflow.set_tracking_uri(tracking.tracking_uri())
    return mlflow.search_runs(experiment_names=[tracking.EXPERIMENT],
                              filter_string=filter_string, output_format="list")


def ids(wa) -> set[str]:
    return set(wa.session_id.tolist())


# --- the model ---------------------------------------------------------------------------


def model_inputs(b: int = 4, n_robot: int = 5, n_state: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, STEPS, n_robot, generator=g),
            torch.randn(b, OBS, n_state, generator=g))


def test_gru_output_shape() -> None:
    torch.manual_seed(0)
    for n_state in (3, 5, 10):
        robot, state = model_inputs(n_state=n_state)
        out = ResidualGRU(5, n_state, HIDDEN)(robot, state, PRED)
        assert out.shape == (4, PRED, n_state)
        assert torch.isfinite(out).all()


def test_gru_with_zero_weights_repeats_the_last_observed_state() -> None:
    model = ResidualGRU(5, 3, HIDDEN)
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
    robot, state = model_inputs()
    out = model(robot, state, PRED)
    assert torch.equal(out, state[:, -1:].expand(-1, PRED, -1))


def test_gru_decoder_feeds_back_its_own_output() -> None:
    torch.manual_seed(1)
    model = ResidualGRU(5, 3, HIDDEN)
    b = torch.tensor([0.1, -0.2, 0.3])
    with torch.no_grad():  # C^t = b whatever the hidden state: each step adds b
        model.head.weight.zero_()
        model.head.bias.copy_(b)
    robot, state = model_inputs()
    out = model(robot, state, PRED)
    expected = state[:, -1:] + torch.arange(1, PRED + 1)[None, :, None] * b
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)
    # every observed tick reaches every prediction
    torch.manual_seed(2)
    model = ResidualGRU(5, 3, HIDDEN)
    base = model(robot, state, PRED)
    for t in range(OBS):
        s2 = state.clone()
        s2[:, t] += 0.5
        changed = (model(robot, s2, PRED) != base).any(dim=-1)
        assert changed.all(), f"observed tick {t} does not reach every prediction"


def test_gru_prediction_of_tick_k_depends_on_robot_up_to_k_minus_1_only() -> None:
    torch.manual_seed(3)
    model = ResidualGRU(5, 3, HIDDEN)
    robot, state = model_inputs()
    base = model(robot, state, PRED)
    for t in range(STEPS):
        r2 = robot.clone()
        r2[:, t] += 1.0
        out = model(r2, state, PRED)
        first = max(0, t + 1 - OBS)  # output j is tick OBS + j; affected iff OBS + j > t
        assert torch.equal(out[:, :first], base[:, :first]), f"robot tick {t} leaks back"
        assert (out[:, first:] != base[:, first:]).any(dim=-1).all(), \
            f"robot tick {t} does not reach ticks {t + 1}.."


def test_gru_encoder_and_decoder_share_one_set_of_weights() -> None:
    n_robot, n_state, h = 5, 10, HIDDEN
    model = ResidualGRU(n_robot, n_state, h)

    def cell(n_in: int) -> int:
        return 3 * h * n_in + 3 * h * h + 2 * 3 * h

    expected = cell(n_robot + n_state) + cell(h) + (h * n_state + n_state)
    assert sum(p.numel() for p in model.parameters()) == expected
    assert [type(m) for m in model.children()] == [nn.GRUCell, nn.GRUCell, nn.Linear]


def test_packed_gru_equals_residual_gru_on_split_inputs() -> None:
    torch.manual_seed(4)
    model = ResidualGRU(5, 5, HIDDEN).eval()
    robot, state = model_inputs(n_state=5)
    future = torch.randn(4, PRED, 5)  # state columns of later ticks: ignored
    x = torch.cat([robot, torch.cat([state, future], dim=1)], dim=-1)
    packed = PackedGRU(model, OBS, PRED)
    out = packed(x)
    assert torch.equal(out, model(robot, state, PRED))
    x[:, OBS:, 5:] = 123.0
    assert torch.equal(packed(x), out)


# --- inputs ------------------------------------------------------------------------------


def test_usable_and_fold_inputs_normalized_to_unit_range(dataset: Params) -> None:
    wa, folds = load(dataset)
    assert 0 < wa.present["H"].sum() < len(wa)  # the haptic gaps cost some windows
    assert usable(wa, "R", None).all()
    np.testing.assert_array_equal(usable(wa, "RH", None), wa.present["H"])
    for fold in [*iter_folds(folds)]:
        k = fold.fold
        norm = MinMaxNormalizer.load(norm_path(dataset.folds.norm_dir, fold.protocol, k))
        for modality, width in (("R", 3), ("RH", 5)):
            mask = wa.in_sessions(fold.train) & usable(wa, modality, None)
            d = fold_inputs(wa.select(mask), modality, norm, None)
            n = int(mask.sum())
            assert d.robot.shape == (n, STEPS, 5)
            assert d.state.shape == (n, OBS, width)
            assert d.target.shape == (n, PRED, 3)
            for a in (d.robot, d.state, d.target):
                assert np.isfinite(a).all()
                assert a.min() >= -1 - 1e-12 and a.max() <= 1 + 1e-12
            # P first, then H; targets are P on the predicted ticks
            np.testing.assert_allclose(d.state[..., :3], norm.transform(wa.P[mask][:, :OBS], "P"))
            np.testing.assert_allclose(d.target, norm.transform(wa.P[mask][:, OBS:], "P"))
            if modality == "RH":
                np.testing.assert_allclose(d.state[..., 3:],
                                           norm.transform(wa.vectors["H"][mask][:, :OBS], "H"))


def test_haptic_normalizer_is_fitted_on_real_haptic_values_only(dataset: Params) -> None:
    _, folds = load(dataset)
    checked = 0
    for fold in [*iter_folds(folds)]:
        if not set(GAP) & set(fold.train):
            continue
        checked += 1
        real = np.concatenate([pq.read_table(Path(dataset.windows.synced_dir) / f"{s}.parquet",
                                             columns=["r_x"])["r_x"].drop_null().to_numpy()
                               for s in fold.train])
        assert real.min() > 0.04  # the handle is always ~5 cm out along x
        norm = MinMaxNormalizer.load(norm_path(dataset.folds.norm_dir, fold.protocol,
                                               fold.fold))
        assert norm.min["H"][0] >= real.min() - 1e-12, fold.name
    assert checked >= 1  # some fold trains on the session with the haptic gap


# --- the stage end to end --------------------------------------------------------------


@pytest.fixture
def spy_jobs(monkeypatch: pytest.MonkeyPatch) -> list:
    """The jobs the stage hands to the stacked trainer (then trained for real)."""
    seen: list = []
    real = train.train_stack

    def spy(jobs, *args, **kwargs):
        seen.extend(jobs)
        return real(jobs, *args, **kwargs)

    monkeypatch.setattr(train, "train_stack", spy)
    return seen


def test_train_stage_end_to_end(params: Params, spy_jobs: list) -> None:
    from mlflow.tracking import MlflowClient

    wa, folds = load(params)
    out = train.run_train_stage(params, "unseen", ["RH"], progress=False)
    fold_list = list(iter_folds(folds, "unseen"))
    assert set(out) == {(m, f.fold, 1) for m in ("RH", "gauss_RH") for f in fold_list}
    # one model per (fold, seed) and kind: the point models' stack, then the Gaussian's,
    # on the same windows with the same seeds
    n = len(fold_list)
    assert len(spy_jobs) == 2 * n
    assert [(j.seed, j.train) for j in spy_jobs[n:]] == [(j.seed, j.train)
                                                          for j in spy_jobs[:n]]
    for job, fold in zip(spy_jobs[:n], fold_list, strict=True):
        k = fold.fold
        assert job.seed == model_seed(1, k)
        # the test sessions never reach training or model selection
        assert ids(job.train.windows) <= set(fold.train)
        assert ids(job.val.windows) <= set(fold.val)
        assert not (ids(job.train.windows) | ids(job.val.windows)) & set(fold.test)
        assert len(job.train.target) == int(
            (wa.in_sessions(fold.train) & wa.present["H"]).sum())
        assert not np.isnan(job.train.state).any()

    # the stage's DVC metric: validation figures only, and what a shorter patience gives
    summary = json.loads((Path(params.train.report_dir) / "unseen-RH.json").read_text())
    assert (summary["protocol"], summary["variant"]) == ("unseen", "R+H")
    for figures, method in ((summary, "RH"), (summary["gaussian"], "gauss_RH")):
        assert figures["models"] == len(fold_list)
        assert figures["best_val_loss_mean"] == pytest.approx(np.mean(
            [r["best_val_loss"] for (m, _, _), r in out.items() if m == method]))
        assert set(figures["shorter_patience"]) == {str(p) for p in range(1, EPOCHS)}
    assert not any("test" in k for k in json.dumps(summary).split('"'))
    assert_drawn(Path(params.train.report_dir) / "unseen-RH.png", hues=1)  # R+H's curves

    fold = get_fold(folds, "unseen", 0)
    # prediction file: the fold's evaluation windows, metrics as logged
    p = read_predictions(prediction_path(params.train.predictions_dir, "unseen", "RH", 0, 1))
    test = wa.select(evaluation_windows(wa, fold))
    assert (p.protocol, p.fold, p.method, p.seed) == ("unseen", 0, "RH", 1)
    assert len(p.start_t_ns) == len(test) > 0
    np.testing.assert_array_equal(p.start_t_ns, test.start_t_ns)
    np.testing.assert_array_equal(p.t_ns, test.t_ns[:, OBS:])
    np.testing.assert_array_equal(p.true, test.human_world[:, OBS:])
    metrics = summarize(p.pred, p.true)
    (run,) = runs("tags.kind = 'gru' and tags.role = 'fold' and tags.fold = '0'")
    assert not any(k.startswith("test_") for k in run.data.metrics)  # evaluate's, not train's
    assert run.data.tags["predictions"] == out[("RH", 0, 1)]["predictions"] == \
        prediction_path(params.train.predictions_dir, "unseen", "RH", 0, 1).as_posix()
    account = run_evaluate(params, progress=False)
    assert account["runs_updated"] == account["files"] == 2 * len(fold_list)
    (run,) = runs("tags.kind = 'gru' and tags.role = 'fold' and tags.fold = '0'")
    pid = run.data.tags["mlflow.parentRunId"]
    (par,) = runs("tags.kind = 'gru' and tags.role = 'parent'")
    assert par.info.run_id == pid
    for key, v in metrics.items():
        assert run.data.metrics[f"test_{key}"] == pytest.approx(v, rel=1e-12, abs=0)
    assert par.data.metrics["test_MDE_mean"] == pytest.approx(np.mean(
        [summarize(q.pred, q.true)["MDE"] for q in (read_predictions(Path(r["predictions"]))
                                                    for (m, _, _), r in out.items()
                                                    if m == "RH")]))
    tags = run.data.tags
    assert (tags["protocol"], tags["modality"], tags["fold"], tags["seed"], tags["stage"]) == \
        ("unseen", "R+H", "0", "1", "train@unseen-RH")
    assert tags["git_commit"] == tracking.git_commit()
    assert tags["stopped_by"] == out[("RH", 0, 1)]["stopped_by"] == "max_epochs"
    assert run.data.params["train_windows"] == str(len(spy_jobs[0].train.target))
    # the windows it trained, was validated and scored on: DVC md5 as digest, sessions
    windows = params.windows.out_dir
    inputs = {d.dataset.name: d for d in run.inputs.dataset_inputs}
    assert set(inputs) == {f"{windows}:{s}" for s in ("train", "val", "test")}  # no latents
    for split, context in (("train", "training"), ("val", "validation"), ("test", "testing")):
        d = inputs[f"{windows}:{split}"]
        assert d.dataset.digest == dvc_md5(windows) and d.dataset.digest.endswith(".dir")
        input_tags = {t.key: t.value for t in d.tags}
        assert input_tags["mlflow.data.context"] == context
        assert input_tags["sessions"].split(",") == sorted(fold.sessions(split))
    assert run.data.params["test_windows"] == str(len(test))

    # one train/val loss per epoch; the kept epoch is the best validation epoch
    client = MlflowClient()
    hist = {m: client.get_metric_history(run.info.run_id, m) for m in ("train_loss", "val_loss")}
    for h in hist.values():
        assert sorted(x.step for x in h) == list(range(EPOCHS))
    val = [x.value for x in sorted(hist["val_loss"], key=lambda x: x.step)]
    assert out[("RH", 0, 1)]["best_epoch"] == int(np.argmin(val))
    assert run.data.metrics["best_val_loss"] == pytest.approx(min(val))
    assert run.data.metrics["stop_epoch"] == EPOCHS - 1

    # the checkpoint opens without unpickling code and reproduces the predictions exactly
    path = checkpoint_path(params, "unseen", "RH", 0, 1)
    raw = torch.load(path, weights_only=True)
    assert set(raw) == {"state_dict", "config", "normalizer", "info"}
    assert raw["info"]["seed"] == 1 and raw["info"]["best_epoch"] == out[("RH", 0, 1)]["best_epoch"]
    model, cfg, norm = load_gru(path)
    assert (cfg.n_robot, cfg.n_state, cfg.hidden) == (5, 5, HIDDEN)
    assert (cfg.obs_steps, cfg.pred_steps, cfg.groups) == (OBS, PRED, ("P", "H"))
    assert raw["config"] == {**cfg.to_dict(), "modality": "RH", "groups": ["P", "H"]}
    assert norm.to_dict() == MinMaxNormalizer.load(
        norm_path(params.folds.norm_dir, "unseen", 0)).to_dict()
    d = fold_inputs(test, "RH", norm, None)
    pred = predict_world(model, d, norm, torch.device("cpu"))
    np.testing.assert_array_equal(pred, p.pred)
    # the Gaussian head's model and file: the head's covariances (world frame, positive
    # definite) with a conformal factor fitted on the fold's validation windows; the point
    # model's file carries the Gaussian of its validation residuals
    n_val = int((wa.in_sessions(fold.val) & wa.present["H"]).sum())
    assert (p.spread.source, p.spread.conformal_windows) == ("residuals", n_val)
    g = read_predictions(prediction_path(params.train.predictions_dir, "unseen", "gauss_RH",
                                         0, 1))
    assert (g.method, g.spread.source, g.spread.conformal_windows) == ("gauss_RH", "head",
                                                                       n_val)
    gmodel, gcfg, _ = load_gru(checkpoint_path(params, "unseen", "gauss_RH", 0, 1))
    assert gcfg.gaussian and gmodel.gaussian and not cfg.gaussian
    assert gcfg == GRUConfig(**{**cfg.to_dict(), "groups": cfg.groups, "gaussian": True})
    g_pred, g_cov, g_yaw = predict_gaussian(gmodel, d, norm, torch.device("cpu"))
    np.testing.assert_array_equal(g_pred, g.pred)
    np.testing.assert_array_equal(g_cov, g.spread.cov)
    np.testing.assert_array_equal(g_yaw, g.spread.yaw_sd)
    check_covariance(g.spread.cov)
    assert (g.spread.conformal > 0).all() and g.spread.conformal.shape == (PRED,)
    # the logged MLflow model carries the checkpoint: its URI loads a Predictor
    served = Predictor.load(f"runs:/{run.info.run_id}/model")
    assert served.config == cfg and served.norm.to_dict() == norm.to_dict()
    # and, as a pyfunc, loads without unpickling anything (models from code + weights)
    import mlflow.pyfunc

    local = Path(mlflow.artifacts.download_artifacts(f"runs:/{run.info.run_id}/model"))
    assert not list(local.rglob("*.pkl")) and "python_model.pkl" not in \
        (local / "MLmodel").read_text()
    x = np.random.default_rng(0).uniform(-1, 1, (3, OBS + PRED, 10)).astype(np.float32)
    with torch.inference_mode():
        want = PackedGRU(model, OBS, PRED)(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(mlflow.pyfunc.load_model(
        f"runs:/{run.info.run_id}/model").predict(x), want, rtol=1e-6, atol=1e-7)


def test_every_seed_of_every_fold_is_trained_and_written(
        params: Params, no_model_logging: None, spy_jobs: list) -> None:
    p = params.model_copy(update={"train": params.train.model_copy(update={"seeds": [4, 9]})})
    out = train.run_train_stage(p, "seen", ["R"], progress=False)
    assert set(out) == {(m, k, s) for m in ("R", "gauss_R") for k in (0, 1) for s in (4, 9)}
    assert sorted(j.seed for j in spy_jobs) == sorted(  # each seed twice: point, Gaussian
        model_seed(s, k) for k in (0, 1) for s in (4, 9) for _ in range(2))
    for k in (0, 1):
        a, b = (read_predictions(prediction_path(p.train.predictions_dir, "seen", "R", k, s))
                for s in (4, 9))
        np.testing.assert_array_equal(a.start_t_ns, b.start_t_ns)
        assert not np.array_equal(a.pred, b.pred)  # different seeds, different models
        assert checkpoint_path(p, "seen", "R", k, 9).is_file()
    (par,) = runs("tags.kind = 'gru' and tags.role = 'parent'")
    assert par.data.metrics["folds"] == 2
    # a fold counts once, with its seed mean: of the validation loss here, of the test
    # metrics once evaluate has scored the files
    assert par.data.metrics["best_val_loss_mean"] == pytest.approx(np.mean(
        [np.mean([out[("R", k, s)]["best_val_loss"] for s in (4, 9)]) for k in (0, 1)]))
    run_evaluate(p, progress=False)
    (par,) = runs("tags.kind = 'gru' and tags.role = 'parent'")
    mde = {key: summarize(q.pred, q.true)["MDE"] for key, q in
           ((key, read_predictions(Path(r["predictions"]))) for key, r in out.items())}
    assert par.data.metrics["test_MDE_mean"] == pytest.approx(np.mean(
        [np.mean([mde[("R", k, s)] for s in (4, 9)]) for k in (0, 1)]))


def test_variants_share_one_stack_and_train_as_they_would_alone(
        params: Params, no_model_logging: None, spy_jobs: list, tmp_path: Path) -> None:
    """R and R+H in one stack (R's state in columns 0-2 of the R+H width) give each variant
    what a stack of that variant alone gives: same epochs, predictions to float rounding."""
    both = train.run_train_stage(params, "seen", ["R", "RH"], progress=False)
    assert [j.columns for j in spy_jobs] == ([(0, 1, 2)] * 2 + [(0, 1, 2, 3, 4)] * 2) * 2
    for modality in ("R", "RH"):
        alone_params = params.model_copy(update={"train": params.train.model_copy(update={
            "predictions_dir": str(tmp_path / f"alone-{modality}")})})
        alone = train.run_train_stage(alone_params, "seen", [modality], progress=False)
        for (m, k, seed), metrics in alone.items():
            ours = both[(m, k, seed)]
            assert (ours["best_epoch"], ours["stop_epoch"]) == (metrics["best_epoch"],
                                                                metrics["stop_epoch"])
            a, b = (read_predictions(prediction_path(p.train.predictions_dir, "seen", m, k,
                                                     seed)) for p in (params, alone_params))
            np.testing.assert_allclose(a.pred, b.pred, rtol=0, atol=1e-5)


def test_regularization_params_reach_each_variants_columns(params: Params) -> None:
    zeros = {"P": 0.0, "H": 0.0, "D": 0.0}
    tp = params.train.model_copy(update={
        "weight_decay": 0.01, "dropout": 0.2, "input_dropout": {**zeros, "D": 0.3},
        "input_noise": {**zeros, "H": 0.05}})
    widths = {"P": 3, "H": 2, "D": 5}
    assert train.state_columns(["R", "RD"], widths) == {"R": (0, 1, 2),
                                                       "RD": (0, 1, 2, 3, 4, 5, 6, 7)}
    assert train.state_columns(["RH", "RHD"], widths)["RHD"] == tuple(range(10))
    reg = train.regularization(tp, "RHD", widths)
    assert (reg.weight_decay, reg.dropout) == (0.01, 0.2)
    assert reg.state_dropout == (0.0,) * 5 + (0.3,) * 5
    assert reg.state_noise == (0.0,) * 3 + (0.05,) * 2 + (0.0,) * 5
    none = tp.model_copy(update={"weight_decay": 0.0, "dropout": 0.0,
                                 "input_dropout": zeros, "input_noise": zeros})
    assert not train.regularization(none, "RHD", widths).stochastic


def test_same_seed_same_metrics(params: Params, no_model_logging: None,
                                tmp_path: Path) -> None:
    first = train.run_train_stage(params, "seen", ["R"], progress=False)
    ckpt = checkpoint_path(params, "seen", "R", 1, 1)
    weights = load_gru(ckpt)[0].state_dict()
    again = train.run_train_stage(params, "seen", ["R"], progress=False)
    assert again == first
    rerun = load_gru(ckpt)[0].state_dict()
    assert all(torch.equal(weights[k], rerun[k]) for k in weights)  # bit-identical
    other = params.model_copy(update={"train": params.train.model_copy(update={
        "seeds": [2], "predictions_dir": str(tmp_path / "other"),
        "models_dir": str(tmp_path / "other_models")})})
    out = train.run_train_stage(other, "seen", ["R"], progress=False)
    assert out[("R", 1, 2)]["best_val_loss"] != first[("R", 1, 1)]["best_val_loss"]


def test_frozen_heads_keep_the_point_models_mean(params: Params,
                                                no_model_logging: None) -> None:
    """``train.gaussian_head: frozen``: each Gaussian model is its point model with a
    fitted spread layer, so its predicted path is the point model's exactly, and its
    training summary has no patience figures (its history counts head-fit steps)."""
    p = params.model_copy(update={"train": params.train.model_copy(
        update={"gaussian_head": "frozen"})})
    out = train.run_train_stage(p, "unseen", ["R"], progress=False)
    root = Path(p.train.predictions_dir)
    for k in (0, 1):
        point = read_predictions(prediction_path(root, "unseen", "R", k, 1))
        gauss = read_predictions(prediction_path(root, "unseen", "gauss_R", k, 1))
        np.testing.assert_array_equal(gauss.pred, point.pred)
        assert gauss.spread is not None and gauss.spread.source == "head"
        assert out[("gauss_R", k, 1)]["stopped_by"] in ("patience", "max_epochs")
        model, config, _ = load_gru(checkpoint_path(p, "unseen", "gauss_R", k, 1))
        assert config.gaussian and model.gaussian
    summary = json.loads((Path(p.train.report_dir) / "unseen-R.json").read_text())
    assert summary["gaussian"]["fit"] == "frozen" and "shorter_patience" not in \
        summary["gaussian"]
    assert "shorter_patience" in summary


def test_failed_model_leaves_no_run_and_a_failed_log_marks_its_run(
        params: Params, monkeypatch: pytest.MonkeyPatch) -> None:
    import mlflow

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    # predicting and saving come before any run: a failure there leaves no run behind
    with monkeypatch.context() as mp:
        mp.setattr(train, "write_predictions", boom)
        with pytest.raises(RuntimeError, match="disk full"):
            train.run_train_stage(params, "unseen", ["R"], progress=False)
    assert not runs("tags.role = 'fold'")
    assert not checkpoint_path(params, "unseen", "R", 0, 1).exists()
    # a failure while logging marks that run FAILED (not present: publishing makes it anew)
    monkeypatch.setattr("hapticguide.pipeline.gru_models.log_gru_model", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        train.run_train_stage(params, "unseen", ["R"], progress=False)
    (run,) = runs("tags.role = 'fold'")
    assert run.info.status == "FAILED"
    assert mlflow.active_run() is None


# --- depth variants with a hand-made latents file ----------------------------------------


def write_latents(params: Params, protocol: str, k: int, fold: dict, wa,
                  missing: set[tuple[str, int]]) -> Path:
    """z_i = 0.01 * tick + i on training sessions, 100 + ... elsewhere; ``missing`` dropped."""
    ticks = {(p, s, int(t)) for p, s, row in zip(wa.participant, wa.session, wa.t_ns,
                                                 strict=True) for t in row}
    ticks = sorted(x for x in ticks if (f"{x[0]}/{x[1]}", (x[2] - T0) // TICK_NS)
                   not in missing)
    train_ids = set(fold.train)
    z = np.array([[(t - T0) / TICK_NS * 0.01 + i + (0 if f"{p}/{s}" in train_ids else 100)
                   for i in range(5)] for p, s, t in ticks], np.float32)
    table = pa.Table.from_arrays([
        pa.array([x[0] for x in ticks]), pa.array([x[1] for x in ticks]),
        pa.array([x[2] for x in ticks], pa.int64()),
        pa.array([x[2] - 30_000_000 for x in ticks], pa.int64()),
        pa.FixedSizeListArray.from_arrays(pa.array(z.reshape(-1), pa.float32()), 5),
    ], schema=latents_schema(5))
    path = latents_path(params.vae.latents_dir, protocol, k)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return path


def test_depth_variant_reads_latents_and_fits_d_on_training_sessions(
        params: Params, no_model_logging: None, spy_jobs: list) -> None:
    wa, folds = load(params)
    fold = get_fold(folds, "unseen", 0)
    gap_session = fold.train[0]
    path = write_latents(params, "unseen", 0, fold, wa,
                         {(gap_session, t) for t in range(10, 13)})
    lat = window_latents(wa, path)
    assert lat.shape == (len(wa), STEPS, 5)
    ok = np.isfinite(lat).all(axis=-1)
    tick = (wa.t_ns - T0) // TICK_NS
    np.testing.assert_allclose(lat[ok][:, 0] % 100, (tick[ok] * 0.01) % 100, atol=1e-5)
    rd = usable(wa, "RD", lat)
    lost = wa.in_sessions([gap_session]) & ~rd
    assert lost.any() and rd[~wa.in_sessions([gap_session])].all()
    np.testing.assert_array_equal(usable(wa, "RHD", lat), rd & wa.present["H"])

    write_latents(params, "unseen", 1, get_fold(folds, "unseen", 1), wa, set())
    train.run_train_stage(params, "unseen", ["RHD"], progress=False)
    d = spy_jobs[0].train
    assert d.state.shape[-1] == 3 + 2 + 5
    assert len(d.target) == int((wa.in_sessions(fold.train) & rd & wa.present["H"]).sum())
    assert np.isfinite(d.state).all() and np.abs(d.state).max() <= 1 + 1e-12
    _, cfg, norm = load_gru(checkpoint_path(params, "unseen", "RHD", 0, 1))
    assert cfg.groups == ("P", "H", "D") and cfg.n_state == 10
    # val/test latents are offset by 100: a D range fitted on them would show it
    assert norm.is_fitted("D") and float(norm.max["D"].max()) < 50
    assert norm.min["D"][0] == pytest.approx(0.01 * tick[wa.in_sessions(fold.train)][
        :, :OBS].min(), abs=1e-5)


# --- the stage ---------------------------------------------------------------------------


def test_stage_rejects_a_modality_not_in_train_modalities(
        params: Params, monkeypatch: pytest.MonkeyPatch) -> None:
    def never(*args, **kwargs):
        raise AssertionError("trained")

    monkeypatch.setattr(train, "train_stack", never)
    p = params.model_copy(update={"train": params.train.model_copy(update={"modalities": ["R"]})})
    with pytest.raises(ValueError, match=r"'RH' is not in train\.modalities"):
        train.run_train_stage(p, "seen", ["RH"], progress=False)
    assert runs("") == []
    assert not Path(params.train.predictions_dir).exists()


def test_stage_rejects_a_haptic_variant_on_data_without_haptic(
        params: Params, monkeypatch: pytest.MonkeyPatch) -> None:
    def never(*args, **kwargs):
        raise AssertionError("trained")

    monkeypatch.setattr(train, "train_stack", never)
    wp = params.windows.model_copy(update={
        "out_dir": str(Path(params.windows.out_dir).with_name("windows_nohaptic"))})
    p = params.model_copy(update={"windows": wp})
    for modality in ("RH", "RHD"):
        with pytest.raises(ValueError, match=r"R\+H.* needs haptic data"):
            train.run_train_stage(p, "unseen", [modality], progress=False)
    assert runs("") == []


def test_stage_rerun_keeps_one_parent(params: Params, no_model_logging: None) -> None:
    first = train.run_train_stage(params, "unseen", ["R"], progress=False)
    root = Path(params.train.predictions_dir)
    stale = prediction_path(root, "unseen", "R", 7, 1)  # a fold of an older folds.json
    stale.write_bytes(prediction_path(root, "unseen", "R", 0, 1).read_bytes())
    old_seed = checkpoint_path(params, "unseen", "R", 0, 5)  # a seed no longer trained
    old_seed.write_bytes(checkpoint_path(params, "unseen", "R", 0, 1).read_bytes())
    again = train.run_train_stage(params, "unseen", ["R"], progress=False)
    assert set(first) == set(again) == {(m, k, 1) for m in ("R", "gauss_R") for k in (0, 1)}
    assert again == first
    assert not stale.exists() and not old_seed.exists()
    assert sorted(p.name for p in (root / "unseen" / "R").iterdir()) == \
        ["fold-0-seed-1.parquet", "fold-1-seed-1.parquet"]
    (par,) = runs("tags.kind = 'gru' and tags.role = 'parent'")
    assert (par.data.tags["kind"], par.data.tags["modality"]) == ("gru", "R")
    children = runs(f"tags.mlflow.parentRunId = '{par.info.run_id}'")
    # an identical rerun finds its runs in the store (its journal's) and makes none
    assert len(children) == 2 and {r.info.status for r in children} == {"FINISHED"}
    assert par.data.metrics["folds"] == 2
    assert par.data.metrics["best_val_loss_mean"] == pytest.approx(
        np.mean([again[("R", k, 1)]["best_val_loss"] for k in (0, 1)]))
    for k in (0, 1):
        assert checkpoint_path(params, "unseen", "R", k, 1).is_file()
