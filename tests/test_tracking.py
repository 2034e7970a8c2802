"""Where MLflow runs go: the repository root, also from DVC's queued-experiment workspaces."""

from __future__ import annotations

from pathlib import Path

import pytest

from hapticguide.pipeline import tracking


def test_root_from_a_queued_experiment_workspace(tmp_path: Path) -> None:
    """``dvc exp run --queue`` runs stages in ``<repo>/.dvc/tmp/exps/<tmp>``, which holds a
    copy of dvc.yaml: its runs must still log into ``<repo>/mlflow.db``."""
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    work = tmp_path / ".dvc" / "tmp" / "exps" / "tmpab12cd"
    (work / "stages").mkdir(parents=True)
    (work / "dvc.yaml").write_text("stages: {}\n")
    assert tracking.repo_root(work) == tmp_path
    assert tracking.repo_root(work / "stages") == tmp_path


def test_root_is_the_nearest_folder_with_dvc_yaml(tmp_path: Path) -> None:
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    (tmp_path / "src" / "pkg").mkdir(parents=True)
    assert tracking.repo_root(tmp_path / "src" / "pkg") == tmp_path


def test_tracking_uri_default_and_override(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert tracking.tracking_uri() == \
        f"sqlite:///{tmp_path.resolve() / 'mlflow.db'}?timeout={tracking.SQLITE_TIMEOUT_S}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert tracking.tracking_uri() == "http://127.0.0.1:5000"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:////team/m.db?timeout=5")
    assert tracking.tracking_uri() == "sqlite:////team/m.db?timeout=5"  # the user's choice


def test_the_experiment_is_marked_as_model_training(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """MLflow 3's UI shows the runs of an experiment tagged custom_model_development; an
    experiment created by an older version gets the tag on the next setup."""
    from mlflow.tracking import MlflowClient

    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/m.db")
    exp_id = tracking.setup()
    client = MlflowClient()
    assert client.get_experiment(exp_id).tags["mlflow.experimentKind"] == \
        "custom_model_development"
    client.set_experiment_tag(exp_id, "mlflow.experimentKind", "genai_development")
    assert tracking.setup() == exp_id
    assert client.get_experiment(exp_id).tags["mlflow.experimentKind"] == \
        "custom_model_development"


def test_two_writers_at_once_lose_no_run(tmp_path: Path) -> None:
    """``dvc exp run --run-all -j 2`` runs two stages against one SQLite store: both create
    it, log runs and metrics at once; none fails with "database is locked"."""
    import os
    import subprocess
    import sys

    from mlflow.tracking import MlflowClient

    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/m.db"}
    script = Path(__file__).with_name("mlflow_writer.py")
    procs = [subprocess.Popen([sys.executable, str(script), str(tmp_path), name, "6"],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for name in ("a", "b")]
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    for p, out in zip(procs, outputs, strict=True):
        assert p.returncode == 0, out[-2000:]
        assert "database is locked" not in out
    client = MlflowClient(env["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name(tracking.EXPERIMENT)
    runs = client.search_runs([exp.experiment_id], "tags.role = 'fold'")
    assert sorted(r.data.tags["modality"] for r in runs) == ["a"] * 6 + ["b"] * 6
    assert all(len(client.get_metric_history(r.info.run_id, "loss")) == 200 for r in runs)


def test_a_server_that_does_not_answer_stops_the_stage_before_training(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """``MLFLOW_TRACKING_URI`` naming a server that is down: the training stages fail at
    once with one line naming it, before reading or training anything (no model file)."""
    from team_server import free_port

    from hapticguide import cli

    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.chdir(tmp_path)
    uri = f"http://127.0.0.1:{free_port()}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    params = Path(__file__).parents[1] / "params.yaml"
    for command in (["train", "seen"], ["vae", "seen"], ["adapt", "R"]):
        assert cli.main(["--params", str(params), *command]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: MLflow tracking server {uri} does not answer ("), err
        assert "unset MLFLOW_TRACKING_URI" in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == [tmp_path / "dvc.yaml"]


def test_the_loser_of_the_experiment_name_race_takes_the_winners(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two workstations starting at once both find no experiment and both create it; the
    store refuses the second name (MLflow's unique-name race), which then takes the first's
    experiment instead of failing its stage."""
    from mlflow.tracking import MlflowClient

    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/m.db")
    exp_id = tracking.setup()  # the winner
    lookups: list[str] = []
    original = MlflowClient.get_experiment_by_name

    def before_the_winner(self, name):  # the loser looked before the winner created it
        lookups.append(name)
        return None if len(lookups) == 1 else original(self, name)

    monkeypatch.setattr(MlflowClient, "get_experiment_by_name", before_the_winner)
    assert tracking.setup() == exp_id
    assert lookups == [tracking.EXPERIMENT, tracking.EXPERIMENT]
