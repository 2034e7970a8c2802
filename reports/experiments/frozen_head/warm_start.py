"""The warm-started Gaussian head: the point model and its frozen head, then the whole
network trained on by NLL, against the jointly trained head (validation windows only).

Why: the frozen head (``compare.py``) saves a stage's NLL stack but loses 0.04 of
validation NLL. Training on from it, all weights free, might recover that in a few
epochs, so the NLL stack would be short instead of gone. Per (protocol, variant): the
point checkpoints ``dvc repro`` wrote, their frozen heads
(:func:`hapticguide.models.frozen_head.fit_frozen_heads`), then one stack of all the
stage's models by NLL from those weights (:func:`~hapticguide.models.stacked_training.train_stack`
with ``start``; the stage's regularization, batch, schedule and patience; learning rate
``--lr``), each model's kept epoch its best validation NLL. Compared with the joint
Gaussian checkpoints on the same validation windows (``compare.val_scores``).

Run from the repository root::

    MLFLOW_DISABLE_TELEMETRY=true .venv/bin/python reports/experiments/frozen_head/warm_start.py
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from compare import OUT, PROTOCOLS, seed_aware, timed, val_scores

from hapticguide import registry
from hapticguide.config import load_params
from hapticguide.data.fold_inputs import prepare_fold
from hapticguide.data.folds import iter_folds, load_folds
from hapticguide.data.predictions import gaussian_method
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.io import atomic_write_json
from hapticguide.models import stacked_training as st
from hapticguide.models.fold_model import checkpoint_path, model_seed
from hapticguide.models.frozen_head import fit_frozen_heads
from hapticguide.models.gru import load_gru
from hapticguide.pipeline.train import regularization, state_columns

CPU = torch.device("cpu")


def warm_stage(params, protocol: str, variant: str, wa, lr: float) -> dict:
    """One stage's models: frozen heads, the warm NLL stack from them, and the paired
    validation NLL against the joint heads, seed-aware (``compare.seed_aware``)."""
    tp = params.train
    setups = [prepare_fold(params, protocol, variant, f, wa)
              for f in iter_folds(load_folds(params.folds.out), protocol)]
    widths = {g: len(setups[0].norm.features[g]) for g in registry.variant(variant).groups}
    columns = state_columns([variant], widths)[variant]
    keys = [(s, seed) for s in setups for seed in tp.seed_list]
    point = [load_gru(checkpoint_path(params, protocol, variant, s.fold, seed))[0].state_dict()
             for s, seed in keys]
    frozen, fit_s = timed(lambda: fit_frozen_heads(point, [(s.train, s.val) for s, _ in keys]))
    jobs = [st.Job(model_seed(seed, s.fold), s.train, s.val,
                   regularization(tp, variant, widths), columns) for s, seed in keys]
    warm, stack_s = timed(lambda: st.train_stack(
        jobs, replace(st.settings_of(tp), gaussian=True, lr=lr), CPU,
        start=[f.state_dict for f in frozen]))
    joint = [val_scores(load_gru(checkpoint_path(params, protocol, gaussian_method(variant),
                                                 s.fold, seed))[0], s)["NLL_loss"]
             for s, seed in keys]
    ids = [(s.fold, seed) for s, seed in keys]
    nll = {"joint": dict(zip(ids, joint, strict=True)),
           "frozen": {k: f.best_val_loss for k, f in zip(ids, frozen, strict=True)},
           "warm": {k: w.best_val_loss for k, w in zip(ids, warm, strict=True)}}
    return {"models": len(keys),
            "NLL_loss": {m: seed_aware(v) for m, v in nll.items()},
            "warm_minus_joint": seed_aware({k: nll["warm"][k] - nll["joint"][k] for k in ids}),
            "warm_worse_than_its_frozen_start": sum(nll["warm"][k] > nll["frozen"][k]
                                                    for k in ids),
            "warm_epochs": {"best_max": max(w.best_epoch for w in warm),
                            "stop_max": max(w.stop_epoch for w in warm)},
            "seconds": {"frozen_fit_wall": fit_s["fit_wall"],
                        "warm_stack_wall": stack_s["fit_wall"]}}


def table(stages: dict) -> str:
    rows = ["| stage | NLL joint | NLL frozen | NLL warm | Δ warm - joint (± fold SE) | "
            "warm worse than its start | warm epochs (best / stop, max) | warm stack s |",
            "|" + "---|" * 8]
    for name, st_ in stages.items():
        f, d = st_["NLL_loss"], st_["warm_minus_joint"]
        rows.append(
            f"| {name} | {f['joint']['mean']:.3f} | {f['frozen']['mean']:.3f} | "
            f"{f['warm']['mean']:.3f} | {d['mean']:+.3f} ± {d['fold_se']:.3f} | "
            f"{st_['warm_worse_than_its_frozen_start']} of {st_['models']} | "
            f"{st_['warm_epochs']['best_max']} / {st_['warm_epochs']['stop_max']} | "
            f"{st_['seconds']['warm_stack_wall']:.0f} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--lr", type=float, default=1e-3,
                    help="learning rate of the warm stack (the stage's own: 3e-3)")
    ap.add_argument("--out", type=Path, default=OUT / "warm_start.json")
    args = ap.parse_args()
    params = load_params(args.params)
    torch.set_num_threads(params.train.threads)
    wa = window_arrays(load_windows(params.windows.out_dir))
    stages = {f"{p}-{v}": warm_stage(params, p, v, wa, args.lr)
              for p in PROTOCOLS for v in params.train.modalities}
    diffs = [s["warm_minus_joint"]["mean"] for s in stages.values()]
    atomic_write_json({"lr": args.lr, "stages": stages, "pooled": {
        "warm_minus_joint_mean": float(np.mean(diffs)),
        "stages_worse": int(sum(d > 0 for d in diffs)), "stages": len(diffs)}}, args.out)
    print(table(stages))


if __name__ == "__main__":
    main()
