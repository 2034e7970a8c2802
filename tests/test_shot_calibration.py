"""Recalibration on a new person's first sessions: a head that is overconfident for the
held-out person (its validation factor, fitted on other people, says nothing of them)
covers 90 % again once the factor is refitted on the person's first sessions, scored on
the sessions after the largest k only."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hapticguide.data.predictions import (
    Predictions,
    Spread,
    read_predictions,
    write_predictions,
)
from hapticguide.evaluation.report import spread_predictions
from hapticguide.evaluation.shot_calibration import (
    session_order,
    shot_eval,
    shots_markdown,
    summarize_shots,
)

SESSIONS, PER_SESSION, STEPS, TICK = 8, 60, 4, 250_000_000


def write_fold(root, fold: int, participant: str, participants: list[str] | None = None,
               point: bool = False) -> None:
    """One unseen fold: the person's positions have SD 0.1 m, the head predicts 0.05 m with
    a validation factor of 1 (``point``: also ``R``, whose Gaussian is the true one);
    sessions written in reverse recording order."""
    rng = np.random.default_rng(fold)
    n = SESSIONS * PER_SESSION
    order = np.repeat(np.arange(SESSIONS)[::-1], PER_SESSION)  # s008 first in the file
    start = (order * 3600 * 4 + np.tile(np.arange(PER_SESSION), SESSIONS)) * TICK
    true = np.zeros((n, STEPS, 3))
    true[..., :2] = 0.1 * rng.standard_normal((n, STEPS, 2))
    spread = Spread(np.full((n, STEPS, 2, 2), 0.05 ** 2) * np.eye(2), np.ones((n, STEPS)),
                    np.ones(STEPS), "head", 500)
    people = np.array(participants * (n // len(participants)) if participants
                      else [participant] * n)
    keys = dict(participant=people, session=np.array([f"s{k + 1:03d}" for k in order]),
                start_t_ns=start, t_ns=start[:, None] + TICK * np.arange(9, 9 + STEPS))
    write_predictions(Predictions(protocol="unseen", fold=fold, method="gauss_R",
                                  pred=np.zeros_like(true), true=true, seed=None, spread=spread,
                                  **keys), root)
    if point:  # the point model: the same means, the true spread as its Gaussian
        wide = replace(spread, cov=spread.cov * 4)
        write_predictions(Predictions(protocol="unseen", fold=fold, method="R",
                                      pred=np.zeros_like(true), true=true, seed=None,
                                      spread=wide, **keys), root)


@pytest.fixture(scope="module")
def summary(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("shots")
    for fold, person in enumerate(["p01", "p02", "p03"]):
        write_fold(root, fold, person, point=True)
    return summarize_shots(spread_predictions(root), [1, 2], n_perm=2000, n_boot=500)


def test_the_persons_first_sessions_recalibrate_the_regions(summary: dict) -> None:
    by = summary["methods"]["gauss_R"]
    assert set(by) == {"val", "k1", "k2"}
    # half the true SD: P(chi2_2 <= 4.605 / 4) = 0.44 of the positions inside
    assert by["val"]["COV90"] == pytest.approx(0.44, abs=0.05)
    for k in ("k1", "k2"):
        assert by[k]["COV90"] == pytest.approx(0.9, abs=0.05)
        assert by[k]["NLL"] < by["val"]["NLL"]
        assert set(by[k]["coverage90_per_participant"]) == {"p01", "p02", "p03"}
        assert len(by[k]["coverage90_per_step"]) == STEPS
    assert by["k1"]["fit_windows_min"] == PER_SESSION
    assert by["k2"]["fit_windows_min"] == 2 * PER_SESSION
    assert by["val"]["fit_windows_min"] == 500
    text = "\n".join(shots_markdown(summary))
    assert "| R Gaussian | k1 | 60 |" in text and "| R Gaussian | val | 500 |" in text
    # the point model's Gaussian is the true one: as validated the overconfident head is
    # far worse on NLL; recalibrated on the first session both are the same Gaussian
    # (one scale each), so no clear difference
    verdicts = summary["verdicts"]["gauss_R_vs_R"]
    assert verdicts["val"]["verdict"] == "worse"
    assert verdicts["k1"]["window_dNLL_k1_nats"] == pytest.approx(0, abs=0.05)
    assert "| R Gaussian vs R, k1 |" in text


def test_fit_and_evaluation_sessions_follow_recording_order(tmp_path) -> None:
    write_fold(tmp_path, 0, "p01")
    path = next(tmp_path.rglob("*.parquet"))
    p = read_predictions(path)
    assert session_order(p) == [f"s{k:03d}" for k in range(1, SESSIONS + 1)]
    ev, fitted = shot_eval(p, path, [1, 3])
    assert fitted == {"val": 500, "k1": PER_SESSION, "k3": 3 * PER_SESSION}
    assert set(ev.keys["session"]) == {f"s{k:03d}" for k in range(4, SESSIONS + 1)}
    assert {len(ev.errors[f"in90_{f}"]) for f in fitted} == {(SESSIONS - 3) * PER_SESSION}
    with pytest.raises(ValueError, match="k = 8 leaves none to evaluate"):
        shot_eval(p, path, [8])


def test_a_fold_of_several_people_is_refused(tmp_path) -> None:
    write_fold(tmp_path, 0, "", participants=["p01", "p02"])
    with pytest.raises(ValueError, match="windows of several participants"):
        summarize_shots(spread_predictions(tmp_path), [1])
