"""A store that never saw the pipeline run still ends ``dvc repro`` complete.

A tiny profile's pipeline runs once (``dvc repro track``: everything the report and the
tracking read) with the embedded SQLite store. Then, with every output current, the store
is replaced by a new, empty one: the embedded store deleted, and an ``mlflow server`` on
127.0.0.1. Each time ``dvc repro`` reruns the ``track`` stage alone, and every GRU,
Gaussian-head, ridge and baseline fold run and parent in the new store carries its test
metrics, and the report's run and verdicts are there. A second ``dvc repro`` makes nothing.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest
from team_server import MlflowServer, project_workspace, sh

from hapticguide.pipeline import tracking

BIN = Path(sys.executable).parent
#: the pipeline up to the report in a few minutes (2 seen folds, 3 unseen, 1 seed)
TINY = {"sim": {"participants": ["p01", "p02", "p03"], "sessions_per_participant": 3,
                "duration_s": [6.0, 8.0], "workers": 1},
        "calibration": {"spread_replicas": 4},
        "ingest": {"workers": 1}, "folds": {"seen_folds": 2},
        "vae": {"epochs": 1, "threads": 1}, "adapt": {"shots": [1]},
        "train": {"max_epochs": 2, "patience": 1, "seeds": 1, "threads": 1}}
#: every kind of fold run that has a prediction file, and so test metrics
SCORED_KINDS = (tracking.GRU_KIND, tracking.GAUSSIAN_KIND, tracking.BASELINE_KIND)


def _runs(uri: str, filter_string: str) -> list:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    assert exp is not None, f"{uri} has no experiment {tracking.EXPERIMENT}"
    return client.search_runs([exp.experiment_id], filter_string, max_results=10000)


def assert_complete(uri: str, predictions: int) -> None:
    """Every prediction file has one fold run with test metrics, every parent of theirs its
    fold means, and the report run checked every parent and found them agreeing."""
    folds = [r for kind in SCORED_KINDS
             for r in _runs(uri, f"tags.role = 'fold' and tags.kind = '{kind}'")]
    assert len({r.data.tags["predictions"] for r in folds}) == len(folds) == predictions
    lacking = [r.info.run_name for r in folds if "test_MDE" not in r.data.metrics]
    assert not lacking, f"fold runs without test metrics in {uri}: {lacking}"
    parents = [r for kind in SCORED_KINDS
               for r in _runs(uri, f"tags.role = 'parent' and tags.kind = '{kind}'")]
    assert {r.info.run_id for r in parents} == {r.data.tags["mlflow.parentRunId"]
                                                for r in folds}
    lacking = [r.info.run_name for r in parents if "test_MDE_mean" not in r.data.metrics]
    assert not lacking, f"parents without test metrics in {uri}: {lacking}"
    assert any(k.startswith("verdict_vs_") for r in parents for k in r.data.tags)
    (report,) = _runs(uri, "tags.role = 'report'")
    assert report.data.metrics["parents_checked"] == len(parents)
    assert report.data.metrics["parents_disagreeing"] == 0


def repro(work: Path, env: dict[str, str]) -> str:
    return sh([str(BIN / "dvc"), "repro", "track"], work, env, timeout=1200).stdout


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """The tiny pipeline, run once with the embedded store; its outputs all current."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env.update({"PATH": f"{BIN}{os.pathsep}{env['PATH']}", "MLFLOW_DISABLE_TELEMETRY": "true",
                "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@127.0.0.1",
                "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@127.0.0.1"})
    work = project_workspace(tmp_path_factory.mktemp("track") / "work", TINY, env)
    repro(work, env)
    return work, env


def predictions(work: Path) -> int:
    return len(list((work / "data" / "predictions").rglob("fold-*.parquet")))


def test_a_deleted_embedded_store_is_filled_from_the_outputs(workspace) -> None:
    work, env = workspace
    db = work / "mlflow.db"
    assert_complete(f"sqlite:///{db}", predictions(work))
    db.unlink()
    shutil.rmtree(work / "mlruns")
    out = repro(work, env)
    assert "Running stage 'track'" in out and "Running stage 'train" not in out
    assert_complete(f"sqlite:///{db}", predictions(work))
    # complete: a second pass adds no run and logs no metric again
    before = {r.info.run_id: r.data.metrics for r in _runs(f"sqlite:///{db}", "")}
    repro(work, env)
    assert {r.info.run_id: r.data.metrics for r in _runs(f"sqlite:///{db}", "")} == before


def test_a_new_tracking_server_gets_every_run(workspace, tmp_path: Path) -> None:
    work, env = workspace
    server = MlflowServer(f"sqlite:///{tmp_path / 'server.db'}", tmp_path / "artifacts",
                          tmp_path / "server.log")
    try:
        out = repro(work, {**env, "MLFLOW_TRACKING_URI": server.uri})
        assert "Running stage 'train" not in out
        assert_complete(server.uri, predictions(work))
        # a replayed GRU run's model is downloadable from the server, as a trained one's
        import mlflow

        from hapticguide.serving.predictor import local_checkpoint

        (run, *_) = _runs(server.uri, f"tags.role = 'fold' and tags.kind = '{tracking.GRU_KIND}'")
        previous = mlflow.get_tracking_uri()  # another test's store may be set in-process
        mlflow.set_tracking_uri(server.uri)
        try:
            assert local_checkpoint(f"runs:/{run.info.run_id}/model").is_file()
        finally:
            mlflow.set_tracking_uri(previous)
    finally:
        server.stop()
