"""Ridge reference: the closed form, penalty choice on validation, the stage's files."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_sessions import OBS, PRED, STEPS, build_dataset

from hapticguide.config import Params
from hapticguide.data.fold_inputs import FoldData
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.data.predictions import prediction_path, read_predictions
from hapticguide.data.windows import evaluation_windows, load_windows, window_arrays
from hapticguide.evaluation.metrics import summarize
from hapticguide.pipeline import ridge


def linear_data(n: int, seed: int, noise: float) -> FoldData:
    """Targets that are an exact linear map of the inputs (plus noise)."""
    rng = np.random.default_rng(seed)
    robot = rng.uniform(-1, 1, (n, STEPS, 5))
    state = rng.uniform(-1, 1, (n, OBS, 3))
    change = 0.1 * np.cumsum(robot[:, OBS - 1:-1, :3], axis=1) + 0.02
    target = state[:, -1:, :3] + change + noise * rng.standard_normal((n, PRED, 3))
    return FoldData(robot=robot, state=state, target=target, windows=None)


def test_ridge_recovers_a_linear_map_and_ignores_the_last_robot_tick() -> None:
    train, val = linear_data(400, 0, 0.0), linear_data(100, 1, 0.0)
    fit = ridge.fit_ridge(train, val, [1e-6, 1.0, 100.0])
    assert fit.penalty == 1e-6
    np.testing.assert_allclose(fit.predict_p(val), val.target, atol=1e-5)
    assert ridge.features(train).shape[1] == (STEPS - 1) * 5 + OBS * 3
    changed = linear_data(100, 1, 0.0)
    changed.robot[:, -1] += 5.0  # the last tick is never an input, as in the GRU
    np.testing.assert_array_equal(fit.predict_p(changed), fit.predict_p(val))


def test_penalty_is_chosen_on_validation_data_only() -> None:
    train = linear_data(60, 2, 0.3)  # few noisy windows: some shrinkage helps
    val = linear_data(400, 3, 0.3)
    fit = ridge.fit_ridge(train, val, [1e-4, 1.0, 10.0, 1e4])
    assert fit.val_loss[fit.penalty] == min(fit.val_loss.values())
    assert fit.penalty > 1e-4
    flipped = linear_data(400, 3, 0.3)
    flipped.target = flipped.state[:, -1:, :3] + 0 * flipped.target  # val says: no change
    assert ridge.fit_ridge(train, flipped, [1e-4, 1.0, 10.0, 1e4]).penalty == 1e4


@pytest.fixture(scope="module")
def dataset(real_params: Params, tmp_path_factory: pytest.TempPathFactory) -> Params:
    return build_dataset(real_params, tmp_path_factory.mktemp("ridge_data"))


def test_stage_writes_every_variant_on_the_gru_evaluation_windows(
        dataset: Params, tmp_path) -> None:
    tp = dataset.train.model_copy(update={"modalities": ["R", "RH"],
                                          "predictions_dir": str(tmp_path / "pred")})
    params = dataset.model_copy(update={"train": tp})
    out = ridge.run_ridge_stage(params, "unseen", track=False)
    wa = window_arrays(load_windows(params.windows.out_dir))
    folds = list(iter_folds(load_folds(params.folds.out), "unseen"))
    assert set(out) == {"R", "RH"}
    for modality in ("R", "RH"):
        for fold in folds:
            k = fold.fold
            p = read_predictions(prediction_path(tp.predictions_dir, "unseen",
                                                 f"ridge_{modality}", k))
            test = wa.select(evaluation_windows(wa, fold))
            np.testing.assert_array_equal(p.start_t_ns, test.start_t_ns)
            np.testing.assert_array_equal(p.true, test.human_world[:, OBS:])
            assert out[modality][k]["predictions"] == str(
                prediction_path(tp.predictions_dir, "unseen", f"ridge_{modality}", k))
            assert 0 < summarize(p.pred, p.true)["MDE"] < 1.0  # metres: a real prediction
            assert out[modality][k]["penalty"] in params.ridge.penalties
