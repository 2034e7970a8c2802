"""The learning curve reruns the whole pipeline per data size and reports what it found."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from conftest import tiny_profile
from figures import assert_drawn

from hapticguide.config import Params, parse_params
from hapticguide.pipeline import learning_curve as lc


@pytest.fixture(scope="module")
def base(real_params: Params, tmp_path_factory: pytest.TempPathFactory) -> Params:
    """Three tiny participants, two seen folds, two seeds, two epochs, R and R+D."""
    data = tiny_profile(real_params, tmp_path_factory.mktemp("lc")).model_dump(mode="json")
    data["sim"]["participants"] = ["p01", "p02", "p03"]
    data["folds"]["seen_folds"] = 2
    data["train"].update(max_epochs=2, patience=1, seeds=2, modalities=["R", "RD"])
    data["vae"]["epochs"] = 1
    return parse_params(data, "tiny learning-curve profile")


@pytest.fixture(scope="module")
def curve(base: Params, tmp_path_factory: pytest.TempPathFactory,
          monkeypatch_module: pytest.MonkeyPatch) -> dict:
    root = tmp_path_factory.mktemp("curve")
    monkeypatch_module.delenv("MLFLOW_TRACKING_URI", raising=False)
    summary = lc.run_learning_curve(base, [3, 2], root / "work", root / "out")
    return {"summary": summary, "root": root}


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


def test_every_size_is_a_pipeline_of_its_own(curve: dict, base: Params) -> None:
    s, root = curve["summary"], curve["root"]
    assert s["sizes"] == [2, 3] and s["seeds"] == [1, 2]
    frame = pd.read_csv(root / "out" / "learning_curve.csv")
    assert sorted(zip(frame["sessions_per_participant"], frame["method"], strict=True)) == \
        [(n, m) for n in (2, 3) for m in sorted(["R", "RD", "delayed_robot"])]
    assert (frame.loc[frame["method"] != "delayed_robot", "seeds"] == 2).all()
    for n in (2, 3):
        folder = root / "work" / f"sessions-{n}"
        folds = json.loads((folder / "folds.json").read_text())
        assert len(folds["sessions"]) == 3 * n  # its own simulation, its own folds
        assert not (folder / "raw").exists()  # raw MCAP removed after sync
        rows = frame[frame["sessions_per_participant"] == n]
        assert (rows["train_windows"] == lc.train_windows(
            lc.size_params(base, n, folder), "seen")).all()
        assert sorted(rows["rank"].dropna()) == [1, 2]
    assert (root / "work" / "mlflow.db").is_file()  # the curve's runs stay apart
    text = (root / "out" / "learning_curve.md").read_text()
    assert "| 2 | R+D vs R |" in text and "learning_curve.png" in text
    assert_drawn(root / "out" / "learning_curve.png", hues=2)
    assert set(s["ranking"]) == {2, 3}


def test_a_finished_size_is_reused(curve: dict, base: Params) -> None:
    root = curve["root"]
    before = {f: f.stat().st_mtime_ns for f in (root / "work").rglob("*.parquet")}
    again = lc.run_learning_curve(base, [2, 3], root / "work", root / "out2")
    assert again["wall_s_per_size"] == curve["summary"]["wall_s_per_size"]
    assert {f: f.stat().st_mtime_ns for f in (root / "work").rglob("*.parquet")} == before
    assert (root / "out2" / "learning_curve.csv").read_text() == \
        (root / "out" / "learning_curve.csv").read_text()


def test_bad_sizes_fail_before_any_work(base: Params, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least two sizes"):
        lc.run_learning_curve(base, [3], tmp_path / "w", tmp_path / "o")
    with pytest.raises(ValueError, match=r"size 1 is below folds.seen_folds = 2"):
        lc.run_learning_curve(base, [1, 3], tmp_path / "w", tmp_path / "o")
    assert not (tmp_path / "w").exists()


def test_stable_size() -> None:
    assert lc.stable_size([(5, "ab"), (8, "ba"), (16, "ab"), (24, "ab")]) == 16
    assert lc.stable_size([(5, "ab"), (8, "ab")]) == 5
    assert lc.stable_size([(5, "ab"), (8, "ba")]) is None


def test_cli_trains_three_seeds_unless_told(monkeypatch: pytest.MonkeyPatch) -> None:
    """The curve's verdicts need a seed SD: the command trains 3 seeds, not the default
    profile's ``train.seeds``, unless ``--seeds`` says otherwise; 0 is refused."""
    from hapticguide.cli import main

    asked: list[list[int]] = []

    def record(params: Params, sizes, work, out, **kw) -> dict:
        asked.append(params.train.seed_list)
        return {"ranking": {}, "stable_from": None, "wall_s_pipelines": 0.0}

    monkeypatch.setattr(lc, "run_learning_curve", record)
    repo_params = str(Path(__file__).resolve().parents[1] / "params.yaml")
    assert main(["--params", repo_params, "learning-curve"]) == 0
    assert main(["--params", repo_params, "learning-curve", "--seeds", "2"]) == 0
    assert asked == [[1, 2, 3], [1, 2]]
    with pytest.raises(SystemExit):
        main(["--params", repo_params, "learning-curve", "--seeds", "0"])
