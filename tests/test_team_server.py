"""A lab's shared setup (docs/team.md): two workstations, one MLflow server on PostgreSQL
with served artifacts, one DVC remote, a registry the robot loads from.

The lab's repository is this project with a tiny profile in ``params.yaml``. Its data, up
to the depth latents, is made once and pushed to the DVC remote; each workstation is a
``git clone`` with a cache of its own, pulls that data and runs a DVC experiment of
``train@seen-*`` (one seed, two folds, two epochs) at the same time as the other. A third
clone checks what arrived; a fourth pulls the first workstation's models and predicts.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
import team_server
from team_server import MlflowServer, Postgres, project_workspace, sh, wait_until

from hapticguide import registry
from hapticguide.models.gru import load_gru
from hapticguide.pipeline import model_registry, tracking
from hapticguide.serving.predictor import Predictor, local_checkpoint

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
#: the stages each workstation reruns: the seen protocol's training, one stage per variant
TARGETS = tuple(f"train@seen-{v.name}" for v in registry.variants())
#: the lab's profile: the pipeline up to train@seen-* in about a minute per workstation
TINY = {"sim": {"participants": ["p01", "p02", "p03"], "sessions_per_participant": 2,
                "duration_s": [6.0, 8.0], "workers": 1},
        "ingest": {"workers": 1}, "folds": {"seen_folds": 2},
        "vae": {"epochs": 1, "threads": 1},
        "train": {"max_epochs": 2, "patience": 1, "seeds": 1, "threads": 1}}
#: the two workstations' experiments: name -> learning rate
EXPERIMENTS = {"alice-lr2": 0.002, "bob-lr4": 0.004}
VARIANTS = ("R", "R+H", "R+D", "R+H+D")


def lab_repository(root: Path, remote: Path, env: dict[str, str]) -> Path:
    """A bare git repository of this project's files (the working tree, so that uncommitted
    work is tested too) with the tiny profile and the lab's DVC remote as default."""
    work = project_workspace(root / "lab-work", TINY, env)
    sh([str(BIN / "dvc"), "remote", "add", "-d", "lab", str(remote)], work, env)
    sh(["git", "commit", "-q", "-am", "lab remote"], work, env)
    sh(["git", "clone", "-q", "--bare", str(work), str(root / "lab.git")], root, env)
    return root / "lab.git"


def load(uri: str) -> str:
    """Download the GRU of an MLflow URI and load it; returns its variant. A depth variant
    is only opened (a predictor needs its fold's VAE as well), the others become a
    :class:`Predictor`."""
    _, config, _ = load_gru(local_checkpoint(uri))
    if "D" not in config.groups:
        assert Predictor.load(uri).config == config
    return config.modality


def predict(clone: Path, model: str, out_dir: Path, env: dict[str, str]) -> str:
    """``hapticguide predict`` of the clone's first recording with ``model``; its output."""
    recording = sorted((clone / "data" / "raw" / "sim").rglob("*.mcap"))[0]
    out = out_dir / "replay.mcap"
    stdout = sh([str(BIN / "hapticguide"), "predict", str(recording), "--model", model,
                 "--out", str(out), "--no-png", "--no-video"], clone, env).stdout
    assert out.stat().st_size > 0
    out.unlink()
    return stdout


class Lab:
    """The shared services; ``origin``: the lab's repository (:func:`lab_repository`)."""

    origin: Path

    def __init__(self, root: Path) -> None:
        self.root = root
        self.pg = Postgres()
        try:
            self.server = MlflowServer(self.pg.url, root / "artifacts", root / "mlflow.log")
        except BaseException:  # pytest.fail too: no PostgreSQL left running
            self.pg.close()
            raise
        self.env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}",
                    "MLFLOW_TRACKING_URI": self.server.uri, "MLFLOW_DISABLE_TELEMETRY": "true",
                    "GIT_AUTHOR_NAME": "lab", "GIT_AUTHOR_EMAIL": "lab@127.0.0.1",
                    "GIT_COMMITTER_NAME": "lab", "GIT_COMMITTER_EMAIL": "lab@127.0.0.1"}

    def clone(self, name: str) -> Path:
        sh(["git", "clone", "-q", str(self.origin), name], self.root, self.env)
        return self.root / name

    def dvc(self, clone: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        return sh([str(BIN / "dvc"), *args], clone, self.env, check=check)

    def client(self):
        from mlflow.tracking import MlflowClient

        return MlflowClient(self.server.uri)

    def runs(self, filter_string: str):
        client = self.client()
        exp = client.get_experiment_by_name(tracking.EXPERIMENT)
        return client.search_runs([exp.experiment_id], filter_string, max_results=10000)

    def close(self) -> None:
        self.server.stop()
        self.pg.close()


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory, monkeypatch_module: pytest.MonkeyPatch):
    import mlflow

    lab = Lab(tmp_path_factory.mktemp("lab"))
    try:
        lab.origin = lab_repository(lab.root, lab.root / "dvc-remote", lab.env)
        monkeypatch_module.setenv("MLFLOW_TRACKING_URI", lab.server.uri)
        mlflow.set_tracking_uri(lab.server.uri)  # this process's loads (another test set one)
        yield lab
    finally:
        lab.close()
    mlflow.set_tracking_uri(None)  # not a dead server for the modules after this one


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


@pytest.fixture(scope="module")
def workstations(lab: Lab) -> dict[str, Path]:
    """The lab's data, made once up to the depth latents and pushed (git and ``dvc push``);
    both workstations pull it and run their experiment at once, which retrains only
    ``train@seen-*``; the first then commits its result and pushes it."""
    upstream = "latents@seen"
    admin = lab.clone("admin")
    lab.dvc(admin, "repro", upstream)
    publish(lab, admin, (upstream,), "the lab's data")
    clones = {name: lab.clone(name) for name in EXPERIMENTS}
    for clone in clones.values():
        lab.dvc(clone, "pull", upstream, "--with-deps")
    results: dict[str, subprocess.CompletedProcess] = {}

    def run(name: str) -> None:
        results[name] = lab.dvc(clones[name], "exp", "run", "-n", name, "-S",
                                f"train.lr={EXPERIMENTS[name]}", *TARGETS, check=False)

    start = time.monotonic()
    threads = [threading.Thread(target=run, args=(n,)) for n in EXPERIMENTS]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print(f"two workstations' experiments at once: {time.monotonic() - start:.0f} s")
    for name, out in results.items():
        assert out.returncode == 0, f"{name}:\n{out.stdout[-3000:]}\n{out.stderr[-5000:]}"
        assert all(f"Running stage '{t}'" in out.stdout for t in TARGETS)
        assert "Running stage 'simulate'" not in out.stdout  # pulled, not rerun
    publish(lab, clones["alice-lr2"], TARGETS, "alice-lr2")
    return clones


def publish(lab: Lab, clone: Path, targets: tuple[str, ...], message: str) -> None:
    """Commit the clone's results, push their data to the DVC remote and the commit."""
    sh(["git", "add", "-A"], clone, lab.env)
    sh(["git", "commit", "-q", "-m", message], clone, lab.env)
    lab.dvc(clone, "push", *targets, "--with-deps")
    sh(["git", "pull", "-q", "--rebase", "origin", "main"], clone, lab.env)
    sh(["git", "push", "-q", "origin", "HEAD:main"], clone, lab.env)


def test_without_postgresql_ci_fails_and_a_workstation_skips(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """CI must run the team tests: there a missing PostgreSQL fails them, with the command
    that installs it; on a developer's machine they skip with the same reason."""
    monkeypatch.setattr(team_server.shutil, "which", lambda name: None)
    monkeypatch.setattr(team_server.glob, "glob", lambda pattern: [])
    reason = "PostgreSQL is not installed: apt-get install -y postgresql"
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match=reason):
        team_server.postgres_bindir()
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception, match=reason):
        team_server.postgres_bindir()


def test_two_workstations_log_to_one_server(lab: Lab, workstations: dict[str, Path]) -> None:
    """From a third clone: one parent per experiment and variant, with its params and DVC
    experiment name; every fold run finished once, its model in the server's store."""
    carol = lab.clone("carol")  # a third machine: nothing of the others' disks
    exp = lab.client().get_experiment_by_name(tracking.EXPERIMENT)
    assert exp.artifact_location.startswith("mlflow-artifacts:"), exp.artifact_location
    ui = sh([str(BIN / "hapticguide"), "ui"], carol, lab.env).stdout
    assert f"open {lab.server.uri}/#/experiments/{exp.experiment_id}?workflowType=" in ui
    parents = lab.runs("tags.role = 'parent' and tags.kind = 'gru'")
    assert sorted((p.data.tags["dvc_exp_name"], p.data.tags["modality"]) for p in parents) \
        == sorted((name, v) for name in EXPERIMENTS for v in VARIANTS)
    assert len({p.info.run_id for p in parents}) == 8
    for p in parents:
        assert float(p.data.params["train.lr"]) == EXPERIMENTS[p.data.tags["dvc_exp_name"]]
        assert p.data.metrics["folds"] == 2
    folds = lab.runs("tags.role = 'fold' and tags.kind = 'gru'")
    keys = Counter((f.data.tags["dvc_exp_name"], f.data.tags["modality"], f.data.tags["fold"])
                   for f in folds)
    assert sorted(keys) == sorted((n, v, str(k)) for n in EXPERIMENTS for v in VARIANTS
                                  for k in (0, 1))
    assert set(keys.values()) == {1}  # nothing duplicated
    by_parent = {p.info.run_id for p in parents}
    for f in folds:
        assert f.info.status == "FINISHED"
        assert f.data.tags["mlflow.parentRunId"] in by_parent
        assert registry.label(load(f"runs:/{f.info.run_id}/model")) == f.data.tags["modality"]
    assert any((lab.root / "artifacts").rglob("*.pt"))  # in the server's store
    for clone in workstations.values():
        assert not (clone / "mlruns").exists()  # not on a workstation's disk


def test_registry_alias_moves_and_keeps_history(lab: Lab, workstations: dict[str, Path],
                                                tmp_path: Path) -> None:
    """Each workstation registers its experiment's models; the alias follows the newest
    registration, the older version stays, and registering again adds nothing. The
    champion predicts and exports by its ``models:/`` URI."""
    names = {v: model_registry.model_name(v) for v in ("R", "RH", "RD", "RHD")}
    outputs = {}
    for ws in ("alice-lr2", "bob-lr4", "bob-lr4"):
        outputs.setdefault(ws, []).append(
            sh([str(BIN / "hapticguide"), "register"], workstations[ws], lab.env).stdout)
    assert outputs["bob-lr4"][1].count("already registered") == 4
    client = lab.client()
    for variant, name in names.items():
        versions = client.search_model_versions(f"name = '{name}'")
        assert sorted(int(v.version) for v in versions) == [1, 2]
        champion = client.get_model_version_by_alias(name, model_registry.ALIAS)
        assert champion.version == "2" and champion.tags["dvc_exp_name"] == "bob-lr4"
        assert {v.tags["dvc_exp_name"] for v in versions} == set(EXPERIMENTS)
        assert champion.tags["modality"] in VARIANTS and champion.tags["protocol"] == "seen"
        run = client.get_run(champion.run_id)
        siblings = lab.runs(f"tags.mlflow.parentRunId = '{run.data.tags['mlflow.parentRunId']}'")
        assert run.data.metrics["best_val_loss"] == \
            min(s.data.metrics["best_val_loss"] for s in siblings)  # validation chooses
        assert load(f"models:/{name}@{model_registry.ALIAS}") == variant
    champion = f"models:/{model_registry.model_name('RH')}@{model_registry.ALIAS}"
    assert "predicted" in predict(workstations["alice-lr2"], champion, tmp_path, lab.env)
    sh([str(BIN / "hapticguide"), "export", champion, "--out", str(tmp_path / "rh.pt2")],
       workstations["alice-lr2"], lab.env)
    assert (tmp_path / "rh.pt2").stat().st_size > 0


def test_a_fresh_clone_pulls_instead_of_retraining(lab: Lab, workstations: dict[str, Path],
                                                   tmp_path: Path) -> None:
    """``dvc pull`` brings the first workstation's data and models: the pipeline is up to
    date, ``dvc repro`` runs nothing, and the pulled model predicts."""
    dave = lab.clone("dave")
    lab.dvc(dave, "pull", *TARGETS, "--with-deps")
    status = lab.dvc(dave, "status", *TARGETS)
    assert "up to date" in status.stdout, status.stdout
    repro = lab.dvc(dave, "repro", *TARGETS)
    assert "Running stage" not in repro.stdout, repro.stdout
    assert all(f"Stage '{t}' didn't change" in repro.stdout for t in TARGETS), repro.stdout
    out = predict(dave, "models/gru/seen-RH/fold-0-seed-1.pt", tmp_path, lab.env)
    assert "predicted" in out


def test_an_old_client_local_experiment_is_refused(lab: Lab,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """An experiment made on the server by an older version, with its artifacts on one
    machine's disk, is reported with what to do, never written to."""
    monkeypatch.setattr(tracking, "EXPERIMENT", "hapticguide-old")
    lab.client().create_experiment("hapticguide-old",
                                   artifact_location=(lab.root / "mlruns").as_uri())
    with pytest.raises(tracking.TrackingStoreError,
                       match=f"experiment 'hapticguide-old' on {lab.server.uri} keeps its "
                             "artifacts at file://.*: rename it on the server"):
        tracking.setup()
    assert not (lab.root / "mlruns").exists()


def test_server_lost_mid_stage_and_postgres_restart(lab: Lab,
                                                    workstations: dict[str, Path]) -> None:
    """PostgreSQL restarts between two stages: nothing is lost. The server then dies while
    train@seen logs: the stage fails naming the server, DVC commits none of its outputs,
    and the rerun after the server is back completes every model."""
    ws = workstations["alice-lr2"]
    before = {r.info.run_id for r in lab.runs("")}
    lab.pg.restart()
    assert {r.info.run_id for r in lab.runs("")} == before
    lock = (ws / "dvc.lock").read_text()
    env = {**lab.env, "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0",
           "MLFLOW_HTTP_REQUEST_TIMEOUT": "5"}
    args = ["exp", "run", "-n", "alice-lr3", "-S", "train.lr=0.003", *TARGETS]
    proc = subprocess.Popen([str(BIN / "dvc"), *args], cwd=ws, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    where = "tags.role = 'fold' and tags.dvc_exp_name = 'alice-lr3'"
    try:
        wait_until(lambda: proc.poll() is not None or bool(lab.runs(where)), 300,
                   "the first fold run of alice-lr3")
        lab.server.stop()
        out = proc.communicate(timeout=600)[0]
    finally:
        if proc.poll() is None:  # the test failed first: no stage left training
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode != 0, out[-3000:]
    assert f"127.0.0.1:{lab.server.port}" in out, out[-3000:]
    assert (ws / "dvc.lock").read_text() == lock  # nothing of the failed stage committed
    lab.server.start()
    lab.dvc(ws, *args)
    parents = lab.runs("tags.role = 'parent' and tags.dvc_exp_name = 'alice-lr3'")
    assert len(parents) == 8  # the rerun added to the same parents: 4 variants, 2 kinds
    finished = lab.runs(f"{where} and attributes.status = 'FINISHED'")
    assert len({(r.data.tags["kind"], r.data.tags["modality"], r.data.tags["fold"])
                for r in finished}) == 16
    assert before <= {r.info.run_id for r in lab.runs("")}
