"""A stage's identity (params it declares, DVC hashes of its inputs, commit) keys its parent
run: an identical rerun reuses the parent, any change makes a new one."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from hapticguide.config import Params
from hapticguide.pipeline import tracking
from hapticguide.pipeline.stage_identity import declared, declared_outs, dvc_md5, stage_identity

ROOT = Path(__file__).parents[1]
DVC = Path(sys.executable).with_name("dvc")


def test_hashes_equal_dvcs_own(tmp_path: Path) -> None:
    """``dvc add`` of a folder (with a Python cache DVC ignores) and of a file writes the same
    md5 as :func:`dvc_md5`, so a run's data tags can be looked up in ``dvc.lock``."""
    data = tmp_path / "data"
    (data / "sub" / "__pycache__").mkdir(parents=True)
    (data / "a.parquet").write_bytes(b"\x00\x01" * 1000)
    (data / "sub" / "b.json").write_text('{"x": 1}\n')
    (data / "sub" / "__pycache__" / "c.cpython-311.pyc").write_bytes(b"cache")
    (tmp_path / "single.txt").write_text("hello\n")
    env = {**os.environ, "DVC_NO_ANALYTICS": "true"}
    subprocess.run([str(DVC), "init", "--no-scm", "-q"], cwd=tmp_path, check=True, env=env)
    shutil.copy(ROOT / ".dvcignore", tmp_path / ".dvcignore")
    for name in ("data", "single.txt"):
        subprocess.run([str(DVC), "add", "-q", name], cwd=tmp_path, check=True, env=env)
        out = yaml.safe_load((tmp_path / f"{name}.dvc").read_text())["outs"][0]
        assert dvc_md5(tmp_path / name) == out["md5"]
    assert dvc_md5(tmp_path / "absent") == "missing"


def test_declaration_comes_from_dvc_yaml(real_params: Params) -> None:
    deps, keys = declared("train@unseen-RD", real_params, ROOT / "dvc.yaml")  # foreach
    assert keys == ["train", "ingest.tick_hz", "tracking.journal_dir"]
    assert {"data/windows", "data/folds.json", "data/norm", "data/latents/unseen",
            "src/hapticguide/pipeline/train.py", "stages/train.py"} <= set(deps)
    assert "src/hapticguide/evaluation/report.py" not in deps
    r_deps, _ = declared("train@unseen-R", real_params, ROOT / "dvc.yaml")
    assert "data/latents/unseen" not in r_deps  # R reads no depth
    ridge, keys = declared("ridge@seen", real_params, ROOT / "dvc.yaml")  # matrix
    assert "data/latents/seen" in ridge
    assert keys == ["ridge", "train.modalities", "tracking.journal_dir"]
    with pytest.raises(ValueError, match="no entry 'train@seen'"):
        declared("train@seen", real_params, ROOT / "dvc.yaml")
    with pytest.raises(ValueError, match="no stage 'training'"):
        declared("training@seen-R", real_params, ROOT / "dvc.yaml")
    assert declared_outs("ridge@seen", real_params, ROOT / "dvc.yaml")[0] == \
        "data/tracking/ridge@seen.json"
    assert "reports/metrics.json" in declared_outs("report", real_params, ROOT / "dvc.yaml")


def _project(tmp_path: Path) -> Path:
    """A workspace with the real dvc.yaml, the stage's code and one data folder."""
    (tmp_path / "src").symlink_to(ROOT / "src")
    (tmp_path / "stages").symlink_to(ROOT / "stages")
    shutil.copy(ROOT / "dvc.yaml", tmp_path / "dvc.yaml")
    (tmp_path / "data" / "windows").mkdir(parents=True)
    (tmp_path / "data" / "windows" / "shard.parquet").write_bytes(b"windows v1")
    return tmp_path


def test_identity_follows_declared_params_inputs_and_commit(real_params: Params,
                                                            tmp_path: Path) -> None:
    root = _project(tmp_path)
    base = stage_identity("baselines@seen", real_params, root, "c1")
    assert stage_identity("baselines@seen", real_params, root, "c1") == base
    assert base.params["baselines.max_delay_steps"] == real_params.baselines.max_delay_steps
    assert base.data["data/windows"] == dvc_md5(root / "data" / "windows")
    assert "src/hapticguide/evaluation/baselines.py" not in base.data  # code is hashed apart
    undeclared = real_params.model_copy(update={"train": real_params.train.model_copy(
        update={"lr": 0.5})})  # baselines do not read train
    assert stage_identity("baselines@seen", undeclared, root, "c1").key == base.key
    changed = real_params.model_copy(update={"baselines": real_params.baselines.model_copy(
        update={"max_delay_steps": 9})})
    other_param = stage_identity("baselines@seen", changed, root, "c1")
    other_commit = stage_identity("baselines@seen", real_params, root, "c2")
    (root / "data" / "windows" / "shard.parquet").write_bytes(b"windows v2")
    other_data = stage_identity("baselines@seen", real_params, root, "c1")
    keys = {i.key for i in (base, other_param, other_commit, other_data)}
    assert len(keys) == 4
    assert other_commit.content_key == base.content_key  # same computation, newer commit
    assert other_data.content_key != base.content_key


def test_parents_are_keyed_by_identity(real_params: Params, tmp_path: Path,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """The issue's case: two DVC experiments that change ``baselines.max_delay_steps`` get a
    parent each (with that param logged), and a rerun of one reuses its parent."""
    from mlflow.tracking import MlflowClient

    root = _project(tmp_path)
    monkeypatch.chdir(root)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/m.db")
    parents = {}
    for exp, delay in (("delay-10", 10), ("delay-9", 9), ("delay-10", 10)):
        monkeypatch.setenv("DVC_EXP_NAME", exp)
        params = real_params.model_copy(update={"baselines": real_params.baselines.model_copy(
            update={"max_delay_steps": delay})})
        ident = tracking.identity("baselines@seen", params)
        parents.setdefault(exp, set()).add(
            tracking.parent_run("baseline", "seen", "delayed_robot", ident))
    assert {k: len(v) for k, v in parents.items()} == {"delay-10": 1, "delay-9": 1}
    client = MlflowClient()
    for exp, ids in parents.items():
        run = client.get_run(next(iter(ids)))
        assert run.data.tags["dvc_exp_name"] == exp
        assert run.data.tags["git_commit"] == tracking.git_commit()
        assert run.data.tags["data.data/windows"].endswith(".dir")
        assert run.data.params["baselines.max_delay_steps"] == exp.split("-")[1]
        assert run.info.run_name == f"baseline-seen-delayed_robot ({exp})"
