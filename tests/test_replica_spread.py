"""Predicted Gaussians against replicated futures whose distribution is known: a
prediction with the true covariance has spread ratio 1 and the replicas' own NLL, one with
twice the true SD has ratio 2; windows without replicas are not scored."""

from __future__ import annotations

import numpy as np
import pytest
from figures import assert_drawn

from hapticguide.data.predictions import (
    Predictions,
    Spread,
    write_predictions,
)
from hapticguide.evaluation.replica_spread import (
    plot_replica_spread,
    replica_markdown,
    score_file,
    summarize_replicas,
)
from hapticguide.evaluation.report import spread_predictions

N, STEPS, REPLICAS = 60, 6, 400
TICK = 250_000_000


def files(root) -> dict:
    """``seen`` fold 0: ``exact`` predicts each window's true mean and covariance,
    ``wide`` twice the SD; replicas for the first 40 windows only."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(N, STEPS, 2, 2)) * 0.03
    cov = a @ np.swapaxes(a, -1, -2) + 1e-4 * np.eye(2)
    mean = rng.normal(size=(N, STEPS, 2))
    t_ns = (np.arange(N)[:, None] * 100 + np.arange(1, STEPS + 1)) * TICK
    keys = dict(participant=np.array(["p01"] * N), session=np.array(["s001"] * N),
                start_t_ns=t_ns[:, 0] - 8 * TICK, t_ns=t_ns)
    futures = {("p01", "s001", int(t_ns[i, 0])): mean[i] + np.einsum(
        "tij,rtj->rti", np.linalg.cholesky(cov[i]), rng.standard_normal((REPLICAS, STEPS, 2)))
        for i in range(40)}
    pred = np.concatenate([mean, np.zeros((N, STEPS, 1))], -1)
    for method, factor in (("gauss_R", 1.0), ("R", 4.0)):
        spread = Spread(cov * factor, np.ones((N, STEPS)), np.ones(STEPS), "head", 100)
        write_predictions(Predictions(protocol="seen", fold=0, method=method, pred=pred,
                                      true=pred, seed=1, spread=spread, **keys), root)
    return futures


@pytest.fixture(scope="module")
def summary(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("replicas")
    futures = files(root)
    return summarize_replicas(spread_predictions(root), futures)


def test_the_true_covariance_has_ratio_one_and_the_replicas_nll(summary: dict) -> None:
    exact, wide = summary["seen"]["methods"]["gauss_R"], summary["seen"]["methods"]["R"]
    assert exact["windows"] == wide["windows"] == 40  # 20 windows have no replicas
    np.testing.assert_allclose(exact["ratio"]["q50"], 1.0, atol=0.08)
    np.testing.assert_allclose(wide["ratio"]["q50"], 2.0, atol=0.16)
    assert exact["ratio_cal"] == exact["ratio"]  # a conformal factor of 1
    np.testing.assert_allclose(exact["nll"], exact["nll_own"], atol=0.05)
    assert all(w > e + 0.3 for w, e in zip(wide["nll"], exact["nll"], strict=True))
    assert max(exact["offset_median"]) < 0.1  # the predicted mean is the true one
    assert exact["true_spread_m_median"] == wide["true_spread_m_median"]
    assert min(exact["true_spread_m_median"]) > 0.01


def test_unmatched_files_score_nothing(tmp_path) -> None:
    files(tmp_path)
    s = summarize_replicas(spread_predictions(tmp_path), {})
    assert s["seen"]["methods"] == {}
    assert "No test window ends at a tick with simulator truth" in "\n".join(
        replica_markdown(s))


def test_section_and_figure(summary: dict, tmp_path) -> None:
    text = "\n".join(replica_markdown(summary))
    assert "| R Gaussian | 40 | 1.0" in text and "| R | 40 | 2.0" in text
    path = tmp_path / "r.png"
    plot_replica_spread(summary, path)
    assert_drawn(path, 1)  # a variant's head and point model share its hue


def test_score_file_keys_by_the_first_predicted_tick(tmp_path) -> None:
    futures = files(tmp_path)
    from hapticguide.data.predictions import read_predictions

    p = read_predictions(next(tmp_path.rglob("gauss_R/*.parquet")))
    shifted = {(a, b, t + TICK): f for (a, b, t), f in futures.items()}
    assert len(score_file(p, shifted)["ratio"]) == 0
    assert len(score_file(p, futures)["ratio"]) == 40
