"""The uncertainty report on prediction files whose truth is known: a Gaussian head that
knows each window's spread must beat a point model's single residual Gaussian on NLL, be
recalibrated to cover 90 %, and be drawn."""

from __future__ import annotations

import numpy as np
import pytest
from figures import assert_drawn

from hapticguide.data.predictions import Predictions, write_predictions
from hapticguide.evaluation import uncertainty as u
from hapticguide.evaluation.report import evaluate_predictions
from hapticguide.evaluation.uncertainty_report import (
    plot_coverage,
    summarize_protocol,
    uncertainty_markdown,
)

SESSIONS, PER_SESSION, STEPS, SEEDS = 24, 40, 4, 3


def write_files(root) -> None:
    """Fold 0 of ``seen``: windows whose position noise SD is 2 cm or 20 cm (half each);
    ``gauss_R`` predicts 0.7 of each window's true SD (overconfident, so recalibration has
    work: a factor of about 2 on the covariance), ``R`` the same means with the pooled
    residual Gaussian;
    three seeds of each, their means jittered by 1 mm."""
    rng = np.random.default_rng(11)
    n = SESSIONS * PER_SESSION
    sd = np.where(rng.random(n) < 0.5, 0.02, 0.2)[:, None] * np.ones(STEPS)
    true = np.zeros((n, STEPS, 3))
    true[..., :2] = sd[..., None] * rng.standard_normal((n, STEPS, 2))
    val_true = sd[..., None] * rng.standard_normal((n, STEPS, 2))  # validation windows
    keys = dict(participant=np.repeat([f"p{i % 4:02d}" for i in range(SESSIONS)], PER_SESSION),
                session=np.repeat([f"s{i:03d}" for i in range(SESSIONS)], PER_SESSION),
                start_t_ns=np.arange(n, dtype=np.int64) * 250_000_000,
                t_ns=np.arange(n * STEPS, dtype=np.int64).reshape(n, STEPS) * 250_000_000)
    for seed in range(1, SEEDS + 1):
        pred = np.zeros_like(true)
        pred[..., :2] = 0.001 * rng.standard_normal((n, STEPS, 2))
        cov = (0.7 * sd)[..., None, None] ** 2 * np.eye(2)
        head = u.head_spread(cov, np.full((n, STEPS), 0.1),
                             (pred, np.concatenate([val_true, true[..., 2:]], -1), cov))
        val = np.zeros_like(true)
        val[..., :2] = val_true
        pooled = u.residual_spread((pred, val, np.zeros((n, STEPS))), np.zeros((n, STEPS)))
        for method, spread in (("gauss_R", head), ("R", pooled)):
            write_predictions(Predictions(protocol="seen", fold=0, method=method,
                                          pred=pred, true=true, seed=seed, spread=spread,
                                          **keys), root)


@pytest.fixture(scope="module")
def summary(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("spread")
    write_files(root)
    return summarize_protocol(evaluate_predictions(root)["seen"], n_perm=2000, n_boot=500)


def test_the_head_that_knows_the_spread_wins_on_nll(summary: dict) -> None:
    assert set(summary["methods"]) == {"R", "gauss_R"}
    by = summary["verdicts"]["gauss_R_vs_R"]
    assert by["NLL"]["verdict"] == by["NLL_cal"]["verdict"] == "better"
    # expected gain: the pooled Gaussian's excess NLL (about 1.6 nats) minus the
    # overconfident head's (about 0.3)
    assert by["NLL"]["window_dNLL_nats"] == pytest.approx(-1.3, abs=0.25)
    assert by["NLL"]["seeds"] == SEEDS
    assert by["MDE"]["verdict"] == "no clear difference"  # the same means
    head = summary["methods"]["gauss_R"]
    # overconfident: its 90 % region covers about 68 % until recalibrated
    assert head["raw"]["COV90"]["mean"] == pytest.approx(0.68, abs=0.04)
    assert head["calibrated"]["COV90"]["mean"] == pytest.approx(0.9, abs=0.03)
    assert all(0.85 < c < 0.95 for c in head["coverage90_per_step"]["calibrated"])
    pooled = summary["methods"]["R"]
    assert pooled["calibrated"]["COV90"]["mean"] == pytest.approx(0.9, abs=0.03)
    # the pooled Gaussian is far less sharp: one ellipse for both kinds of window
    assert pooled["calibrated"]["AREA90"]["mean"] > head["calibrated"]["AREA90"]["mean"]
    assert head["file"]["minADE20"]["mean"] < head["file"]["minFDE20"]["mean"] + 1
    assert head["conformal_windows_min"] == SESSIONS * PER_SESSION
    # per participant: every one of the four covered about 90 % after recalibration
    assert list(head["coverage90_per_participant"]) == [f"p{i:02d}" for i in range(4)]
    assert all(0.85 < c < 0.95 for c in head["coverage90_per_participant"].values())


def test_the_markdown_and_the_figure(summary: dict, tmp_path) -> None:
    text = uncertainty_markdown({"seen": summary})
    assert "| R Gaussian |" in text and "| R Gaussian vs R, NLL |" in text
    assert "better" in text and "Recalibrated on the validation windows" in text
    assert "| Method | p00 | p01 | p02 | p03 |" in text
    path = tmp_path / "coverage.png"
    plot_coverage("seen", summary, path)
    assert_drawn(path, hues=1)
