"""Few-shot adaptation: what each method may change, how the sessions are split, the stage."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from figures import assert_drawn
from synthetic_sessions import HIDDEN, build_dataset

from hapticguide.config import Params
from hapticguide.data.features import ModelData
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.data.predictions import read_predictions
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.models.adaptation import finetune, finetune_stack, loss, reptile, reptile_stack
from hapticguide.models.gru import ResidualGRU
from hapticguide.pipeline import adapt as adapt_stage
from hapticguide.pipeline import tracking, train

TICKS = 80  # 57 windows a session: room for a validation quarter


def _data(n: int, seed: int, shift: float = 0.0) -> ModelData:
    rng = np.random.default_rng(seed)
    robot = rng.normal(0, 0.3, (n, 20, 5)).astype(np.float32)
    state = rng.normal(0, 0.3, (n, 8, 3)).astype(np.float32)
    target = (state[:, -1:, :] + shift + rng.normal(0, 0.01, (n, 12, 3))).astype(np.float32)
    return ModelData(robot, state, target)


def _model() -> ResidualGRU:
    torch.manual_seed(0)
    return ResidualGRU(5, 3, HIDDEN).eval()


@pytest.mark.parametrize("layers, changed", [("head", {"head"}),
                                             ("last", {"cell2", "head"}),
                                             ("all", {"cell1", "cell2", "head"})])
def test_finetune_changes_only_its_layers_and_never_loses_on_validation(layers, changed):
    model = _model()
    before = copy.deepcopy(model.state_dict())
    train_d, val_d = _data(64, 1, shift=0.2), _data(16, 2, shift=0.2)  # a biased new person
    fit = finetune(model, train_d, val_d, layers=layers, max_steps=30, eval_every=5, lr=0.01,
                   batch_size=16, grad_clip=5.0, seed=3)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())  # a copy
    moved = {k.split(".")[0] for k, v in fit.model.state_dict().items()
             if not torch.equal(v, before[k])}
    assert moved == changed
    assert fit.best_step > 0 and [s for s, _ in fit.val_loss] == [0, 5, 10, 15, 20, 25, 30]
    assert loss(fit.model, val_d) == pytest.approx(min(v for _, v in fit.val_loss))
    assert loss(fit.model, val_d) < loss(model, val_d)
    again = finetune(model, train_d, val_d, layers=layers, max_steps=30, eval_every=5,
                     lr=0.01, batch_size=16, grad_clip=5.0, seed=3)
    assert all(torch.equal(v, again.model.state_dict()[k])
               for k, v in fit.model.state_dict().items())  # deterministic


def test_finetune_keeps_the_start_when_adapting_only_hurts():
    model = _model()
    with torch.no_grad():  # a zero head repeats the last state: right for unshifted targets
        model.head.weight.zero_()
        model.head.bias.zero_()
    fit = finetune(model, _data(64, 1, shift=0.5), _data(16, 2), layers="all",
                   max_steps=20, eval_every=5, lr=0.05, batch_size=16, grad_clip=5.0, seed=3)
    assert fit.best_step == 0
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in fit.model.state_dict().items())


def test_reptile_moves_towards_the_tasks():
    model = _model()
    tasks = [_data(32, s, shift=0.3) for s in range(3)]
    meta = reptile(model, tasks, iterations=10, inner_steps=4, meta_lr=0.5, lr=0.01,
                   batch_size=16, grad_clip=5.0, seed=0)
    probe = _data(32, 9, shift=0.3)
    assert loss(meta, probe) < loss(model, probe)
    with pytest.raises(ValueError, match="at least one training task"):
        reptile(model, [], iterations=1, inner_steps=1, meta_lr=0.5, lr=0.01, batch_size=4,
                grad_clip=5.0, seed=0)


def _models(n: int) -> list[ResidualGRU]:
    out = []
    for i in range(n):
        torch.manual_seed(i)
        out.append(ResidualGRU(5, 3, HIDDEN).eval())
    return out


def _same_model(a: ResidualGRU, b: ResidualGRU) -> None:
    for k, v in a.state_dict().items():
        torch.testing.assert_close(v, b.state_dict()[k], rtol=1e-4, atol=1e-5)


def test_stacked_finetune_equals_finetune_model_by_model():
    """Different starts, data sizes (a set smaller than a batch, one not a multiple of it),
    layers and seeds in one stack: each model as if adapted alone."""
    models = _models(4)
    trains = [_data(n, 10 + i, shift=0.2) for i, n in enumerate((40, 9, 33, 64))]
    vals = [_data(n, 20 + i, shift=0.2) for i, n in enumerate((12, 5, 8, 16))]
    layers, seeds = ["head", "last", "all", "all"], [3, 4, 5, 6]
    kw = {"max_steps": 12, "eval_every": 4, "lr": 0.01, "batch_size": 16, "grad_clip": 5.0}
    stacked = finetune_stack(models, trains, vals, layers, seeds, **kw)
    for i, got in enumerate(stacked):
        ref = finetune(models[i], trains[i], vals[i], layers=layers[i], seed=seeds[i], **kw)
        assert got.best_step == ref.best_step and got.steps == ref.steps
        assert [s for s, _ in got.val_loss] == [s for s, _ in ref.val_loss]
        np.testing.assert_allclose([v for _, v in got.val_loss],
                                   [v for _, v in ref.val_loss], rtol=1e-4)
        _same_model(got.model, ref.model)


def test_stacked_finetune_splits_a_stack_that_does_not_fit(monkeypatch):
    """Models that do not fit half of the free memory run as consecutive smaller stacks,
    with the same results; none is dropped."""
    from hapticguide.models import adaptation

    models = _models(3)
    trains = [_data(30, 40 + i) for i in range(3)]
    vals = [_data(8, 50 + i) for i in range(3)]
    kw = {"max_steps": 6, "eval_every": 3, "lr": 0.01, "batch_size": 16, "grad_clip": 5.0}
    whole = finetune_stack(models, trains, vals, ["all"] * 3, [1, 2, 3], **kw)
    sizes = []
    real = adaptation.stack_size
    monkeypatch.setattr(adaptation, "stack_size",
                        lambda jobs, s, dev: sizes.append(len(jobs)) or min(2, real(jobs, s, dev)))
    split = finetune_stack(models, trains, vals, ["all"] * 3, [1, 2, 3], **kw)
    assert sizes[0] == 3 and len(split) == 3
    for a, b in zip(whole, split, strict=True):
        assert a.best_step == b.best_step
        _same_model(a.model, b.model)


def test_stacked_reptile_equals_reptile_model_by_model():
    models = _models(3)
    tasks = [[_data(n, 30 + 3 * i + j) for j, n in enumerate((20, 35, 12)[: i + 1])]
             for i in range(3)]
    kw = {"iterations": 4, "inner_steps": 3, "meta_lr": 0.5, "lr": 0.01, "batch_size": 16,
          "grad_clip": 5.0}
    stacked = reptile_stack(models, tasks, [7, 8, 9], **kw)
    for i, got in enumerate(stacked):
        _same_model(got, reptile(models[i], tasks[i], seed=7 + i, **kw))


def test_too_many_shots_names_the_participant_and_the_key():
    with pytest.raises(ValueError, match=r"adapt.shots: participant p07 has 3 sessions.*k = 3"):
        adapt_stage.split_sessions(["p07/a", "p07/b", "p07/c"], [1, 3], "p07")
    shots, evaluation = adapt_stage.split_sessions(["p/a", "p/b", "p/c", "p/d"], [1, 2], "p")
    assert shots == {1: ["p/a"], 2: ["p/a", "p/b"]} and evaluation == ["p/c", "p/d"]


# --- the stage on synthetic sessions ------------------------------------------------------


@pytest.fixture(scope="module")
def stage(real_params: Params, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Seen and unseen R trained on the synthetic sessions, then the adapt stage."""
    root = tmp_path_factory.mktemp("adapt")
    params = build_dataset(real_params, root, ticks=TICKS)
    params = params.model_copy(update={"train": params.train.model_copy(update={"seeds": 2}),
                                       "adapt": params.adapt.model_copy(update={
                                           "shots": [1], "max_steps": 10, "out_dir":
                                           str(root / "adapt"), "report_dir":
                                           str(root / "reports"), "reptile":
                                           params.adapt.reptile.model_copy(
                                               update={"iterations": 3})})})
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root}/m.db")
        mp.setattr("hapticguide.pipeline.gru_models.log_gru_model", lambda checkpoint: None)
        for protocol in ("seen", "unseen"):
            train.run_train_stage(params, protocol, ["R"], progress=False)
        out = adapt_stage.run_adapt_stage(params, "R", progress=False)
        parents = tracking.MlflowClient().search_runs(
            [tracking.setup()], "tags.role = 'parent' and tags.kind = 'adapt'")
    return {"params": params, "out": out, "root": root, "parents": parents}


def test_adaptation_and_evaluation_sessions_never_overlap(stage):
    params = stage["params"]
    wa = window_arrays(load_windows(params.windows.out_dir))
    for fold in iter_folds(load_folds(params.folds.out), "unseen"):
        order = adapt_stage.recording_order(wa, fold.test)
        shots, evaluation = adapt_stage.split_sessions(order, [1], fold.participant)
        tr, va = adapt_stage.adaptation_split(wa, shots[1], params.adapt.val_fraction)
        assert tr.any() and va.any() and not (tr & va).any()
        assert wa.t_ns[tr, -1].max() < wa.start_t_ns[va].min()  # no shared tick
        assert set(wa.session_id[tr | va]) == set(shots[1])
        for method in ("none", "seen", "finetune_all-k1", "reptile-k1"):
            p = read_predictions(Path(params.adapt.out_dir) / "R" / "unseen" / f"R-{method}"
                                 / f"fold-{fold.fold}-seed-1.parquet")
            assert set(p.session) == {s.split("/")[1] for s in evaluation}


def test_report_rows_and_mlflow(stage):
    rows = stage["out"]["summary"]["R"]
    methods = {(r["method"], r["k"]) for r in rows}
    assert methods == {("none", None), ("seen", None)} | {
        (m, 1) for m in stage["params"].adapt.methods}
    windows = {r["windows"] for r in rows}
    assert len(windows) == 1  # every row scored the same evaluation windows
    for r in rows:
        if r["method"] not in ("none", "seen"):
            assert {"value", "ci95_low", "ci95_high"} <= set(r["gap_closure"])
            assert r["vs_none"]["verdict"] in ("better", "worse", "no clear difference")
    reports = Path(stage["params"].adapt.report_dir)
    assert json.loads((reports / "R.json").read_text()) == stage["out"]["summary"]
    assert "| fine-tune head | 1 |" in (reports / "R.md").read_text()
    assert_drawn(reports / "R.png", hues=3)  # the methods' error bars
    parents = stage["parents"]
    assert sorted(p.data.tags["modality"] for p in parents) == sorted(
        f"R-{m}-k1" for m in stage["params"].adapt.methods)
    assert all(p.data.tags["stage"] == "adapt@R" for p in parents)


def test_the_stage_is_deterministic(stage, tmp_path):
    params = stage["params"]
    again = params.model_copy(update={"adapt": params.adapt.model_copy(update={
        "out_dir": str(tmp_path / "adapt"), "report_dir": str(tmp_path / "reports")})})
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/m.db")
        out = adapt_stage.run_adapt_stage(again, "R", track=False, progress=False)
    assert out["summary"] == stage["out"]["summary"]
    first = Path(params.adapt.report_dir)
    assert (tmp_path / "reports" / "R.md").read_text() == (first / "R.md").read_text()
    shutil.rmtree(tmp_path / "adapt")
