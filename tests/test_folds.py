"""Cross-validation folds and per-fold normalizers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_windows import HIST, OBS, PRED, straight, synced_table

from hapticguide.config import FoldParams
from hapticguide.data.folds import (
    Fold,
    get_fold,
    iter_folds,
    load_folds,
    make_folds,
    validate_folds,
    write_folds,
)
from hapticguide.data.normalize import MinMaxNormalizer
from hapticguide.data.windows import session_windows, windows_table
from hapticguide.pipeline.windows import write_normalizers

PARTICIPANTS = {f"p{i:02d}": [f"s{j:03d}" for j in range(n)]
                for i, n in enumerate([8, 8, 7, 12, 5, 9], start=1)}


def fold_params(tmp_path: Path | None = None, seed: int = 7, k: int = 5,
                val: float = 0.15) -> FoldParams:
    root = tmp_path or Path("unused")
    return FoldParams(seed=seed, seen_folds=k, val_fraction=val,
                      out=str(root / "folds.json"), norm_dir=str(root / "norm"))


@pytest.fixture(scope="module")
def folds() -> dict:
    return make_folds(PARTICIPANTS, fold_params())


def all_ids() -> set[str]:
    return {f"{p}/{s}" for p, ss in PARTICIPANTS.items() for s in ss}


# --- folds -------------------------------------------------------------------------------


@pytest.mark.parametrize("protocol", ["seen", "unseen"])
def test_no_session_in_two_roles_and_every_session_in_one(folds: dict, protocol: str) -> None:
    entries = list(iter_folds(folds, protocol))
    assert len(entries) == (5 if protocol == "seen" else len(PARTICIPANTS))
    for f in entries:
        tr, va, te = set(f.train), set(f.val), set(f.test)
        assert not tr & va and not tr & te and not va & te, f.name
        assert len(f.train) + len(f.val) + len(f.test) == len(all_ids())
        assert tr | va | te == all_ids()
        assert va, f"{f.name}: no validation session"


def test_seen_each_session_tested_exactly_once(folds: dict) -> None:
    tested = [s for f in list(iter_folds(folds, "seen")) for s in f.test]
    assert sorted(tested) == sorted(all_ids())


def test_seen_is_stratified_by_participant(folds: dict) -> None:
    for f in list(iter_folds(folds, "seen")):
        per_p = {p: sum(s.startswith(p + "/") for s in f.test) for p in PARTICIPANTS}
        for p, n in per_p.items():  # every participant in every test fold, in its share
            assert len(PARTICIPANTS[p]) // 5 <= n <= -(-len(PARTICIPANTS[p]) // 5), (f, p)
        assert {s.split("/")[0] for s in f.train} == set(PARTICIPANTS)
    sizes = [len(f.test) for f in list(iter_folds(folds, "seen"))]
    assert max(sizes) - min(sizes) <= 1  # the deal continues across participants


def test_unseen_leaves_exactly_one_participant_out(folds: dict) -> None:
    for k, f in enumerate(list(iter_folds(folds, "unseen"))):
        held = sorted(PARTICIPANTS)[k]
        assert f.fold == k and f.participant == held
        assert sorted(f.test) == sorted(f"{held}/{s}" for s in PARTICIPANTS[held])
        assert not any(s.startswith(held + "/") for s in f.train + f.val)


def test_validation_share_is_stratified(folds: dict) -> None:
    for f in iter_folds(folds):
        n_train = len(f.train) + len(f.val)
        n_val = len(f.val)
        assert n_val == round(0.15 * n_train)
        for p in PARTICIPANTS:  # each participant's share is its quota, rounded down or up
            own = sum(s.startswith(p + "/") for s in f.train + f.val)
            if own == 0:
                continue  # the held-out participant of an unseen fold
            quota = n_val * own / n_train
            got = sum(s.startswith(p + "/") for s in f.val)
            assert int(quota) <= got <= int(quota) + 1, (f.name, p, got, quota)
            assert any(s.startswith(p + "/") for s in f.train)  # nobody loses all training


def test_deterministic_for_a_seed() -> None:
    a = make_folds(PARTICIPANTS, fold_params(seed=11))
    b = make_folds({p: list(reversed(s)) for p, s in reversed(PARTICIPANTS.items())},
                   fold_params(seed=11))
    assert a == b  # input order does not matter
    c = make_folds(PARTICIPANTS, fold_params(seed=12))
    assert a["protocols"]["seen"] != c["protocols"]["seen"]


def test_impossible_protocols_raise_clearly() -> None:
    few = {**PARTICIPANTS, "p07": ["s000", "s001", "s002"]}
    with pytest.raises(ValueError, match=r"p07 has 3") as err:
        make_folds(few, fold_params())
    assert "seen_folds = 5" in str(err.value)
    with pytest.raises(ValueError, match="at least 2 participants"):
        make_folds({"p01": PARTICIPANTS["p01"]}, fold_params())
    with pytest.raises(ValueError, match="training session"):
        make_folds({"a": ["s0", "s1"]}, fold_params(k=2))  # seen folds train on 1 session
    with pytest.raises(ValueError, match="both taking part and excluded"):
        make_folds(PARTICIPANTS, fold_params(), excluded={"p01/s000": "too short"})
    with pytest.raises(ValueError, match="no session has windows"):
        make_folds({"a": []}, fold_params())


def test_minimum_validation_is_one_session() -> None:
    f = make_folds({"a": ["s0", "s1"], "b": ["s0", "s1"]}, fold_params(k=2, val=0.01))
    for fold in iter_folds(f):
        assert len(fold.val) == 1 and fold.train


def test_file_round_trip_excluded_and_counts(tmp_path: Path) -> None:
    counts = {sid: 3 for sid in all_ids()}
    f = make_folds(PARTICIPANTS, fold_params(tmp_path), excluded={"p01/s099": "too short"},
                   windows=counts)
    path = write_folds(f, tmp_path / "folds.json")
    back = load_folds(path)
    assert back == f
    assert back["excluded"] == {"p01/s099": "too short"}
    assert "p01/s099" not in back["sessions"]
    fold = get_fold(back, "seen", 2)
    assert fold.windows["test"] == 3 * len(fold.test)
    bad = json.loads(json.dumps(back))
    bad["protocols"]["seen"][0]["val"].append(bad["protocols"]["seen"][0]["test"][0])
    with pytest.raises(ValueError, match="both val and test"):
        validate_folds(bad)


# --- normalizer --------------------------------------------------------------------------


def test_transform_range_inverse_and_constant_feature() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0, 3, (50, 20, 3))
    x[..., 2] = 1.25  # constant feature
    norm = MinMaxNormalizer({"P": ("a", "b", "c")}).fit({"P": x})
    y = norm.transform(x, "P")
    assert y[..., :2].min() == pytest.approx(-1) and y[..., :2].max() == pytest.approx(1)
    assert (np.abs(y) <= 1 + 1e-12).all()
    assert (y[..., 2] == 0).all()
    np.testing.assert_allclose(norm.inverse_transform(y, "P"), x, rtol=0, atol=1e-12)


def test_haptic_fitted_only_from_windows_with_haptic() -> None:
    H = np.full((4, 20, 2), np.nan)
    H[1], H[3] = 0.02, -0.05
    arrays = {"R": np.zeros((4, 20, 5)), "P": np.zeros((4, 20, 3)), "H": H}
    norm = MinMaxNormalizer().fit(arrays)
    np.testing.assert_array_equal(norm.min["H"], [-0.05, -0.05])
    np.testing.assert_array_equal(norm.max["H"], [0.02, 0.02])
    assert norm.counts["H"]["windows"] == 2 and norm.fitted_on["windows"] == 4
    none = MinMaxNormalizer().fit({**arrays, "H": np.full((4, 20, 2), np.nan)})
    with pytest.raises(ValueError, match="not fitted"):
        none.transform(np.zeros(2), "H")


def test_json_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    arrays = {"R": rng.normal(size=(9, 20, 5)), "P": rng.normal(size=(9, 20, 3)),
              "H": rng.normal(size=(9, 20, 2)) / 3}
    norm = MinMaxNormalizer().fit(arrays, sessions=["p/b", "p/a"], protocol="seen", fold=0)
    back = MinMaxNormalizer.load(norm.save(tmp_path / "n.json"))
    assert back.to_dict() == norm.to_dict()
    assert back.fitted_on["sessions"] == ["p/a", "p/b"] and back.fitted_on["windows"] == 9
    assert back.to_dict()["groups"]["R"]["features"] == ["v_l", "v_r", "dx_R", "dy_R", "dth_R"]
    for g, a in arrays.items():
        np.testing.assert_array_equal(back.transform(a, g), norm.transform(a, g))


def test_fold_normalizer_is_fitted_on_training_sessions_only(tmp_path: Path) -> None:
    """Test sessions move faster and stand further back: their extremes must not leak."""
    sessions: dict[str, list[str]] = {}
    parts = []
    for p in ("a", "b"):
        for i in range(3):
            fast = i == 0  # session s0 of each participant has its own, wider range
            robot, human = straight(30, speed=1.2 if fast else 0.4, behind=2.0 if fast else 0.8)
            parts.append(session_windows(synced_table(p, f"s{i}", robot, human), OBS, PRED, HIST))
            sessions.setdefault(p, []).append(f"s{i}")
    table = windows_table(parts, OBS, PRED, HIST, 4.0)
    fp = fold_params(tmp_path, k=3, val=0.2)
    # a hand-made fold: the fast sessions are test, so the fitted range must be the slow one
    hand = {"protocols": {"seen": [Fold("seen", 0, "seen-0", None, ("a/s1", "b/s1", "b/s2"),
                                         ("a/s2",), ("a/s0", "b/s0")).to_dict()]}}
    paths = write_normalizers(fp, hand, table)
    norm = MinMaxNormalizer.load(paths["seen-0"])
    assert norm.fitted_on["sessions"] == ["a/s1", "b/s1", "b/s2"]
    assert norm.fitted_on["windows"] == 3 * (30 - HIST - OBS - PRED + 1)
    assert norm.max["R"][2] == pytest.approx(0.1)  # slow: 0.4 m/s -> 0.1 m per tick
    assert norm.min["P"][0] == pytest.approx(-0.8)
    fast = [p for p in parts if p.session == "s0"]
    assert norm.transform(fast[0].R, "R")[..., 2].max() > 1  # test range not seen in fit
    assert norm.transform(fast[0].P, "P")[..., 0].min() < -1
    # the real folds of both protocols: every normalizer reflects exactly its train sessions
    folds = make_folds(sessions, fp)
    paths = write_normalizers(fp, folds, table)
    assert set(paths) == {"seen-0", "seen-1", "seen-2", "unseen-0", "unseen-1"}
    for f in iter_folds(folds):
        norm = MinMaxNormalizer.load(paths[f.name])
        assert norm.fitted_on["sessions"] == sorted(f.train)
        fast_in_train = any(s.endswith("/s0") for s in f.train)
        assert norm.max["R"][2] == pytest.approx(0.3 if fast_in_train else 0.1)
        assert norm.min["P"][0] == pytest.approx(-2.0 if fast_in_train else -0.8)
    # stale normalizer files (the hand-made fold's, a removed fold's) are gone on rewrite
    (tmp_path / "norm" / "seen-9.json").write_text("{}")
    write_normalizers(fp, folds, table)
    assert not (tmp_path / "norm" / "seen-9.json").exists()
