"""Choose the GRU's batch size: wall time and validation loss of whole train stages.

Usage: ``python bench/bench_batch.py [--variants all] [--grid 32:0.003,64:0.005]
[--out bench/results/batch.json]`` from a workspace where ``dvc repro`` has run up to the
latents (it reads the window shards and latents).

The batch size is not in the paper. For each (batch, learning rate) of the grid, the
``train`` stage of each variant (by default two, ``seen`` R and ``unseen`` R+H; ``all``:
every protocol and modality of ``train.modalities``) runs as the pipeline runs it (every
fold, early stopping, the learning-rate schedule), and the figures are the
stage's wall time and its models' mean best **validation** loss: test metrics play no
part in the choice. A larger batch runs more windows per second
(``bench/results/train.json``) but takes fewer steps per epoch, so it needs more epochs;
which wins is what this measures. Models and predictions go to a scratch folder, MLflow
runs to a scratch store.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from results_file import write_results

from hapticguide.config import load_params

GRID = ((32, 0.003), (64, 0.003), (64, 0.005), (128, 0.005))
VARIANTS = (("seen", "R"), ("unseen", "RH"))


def grid(text: str) -> tuple[tuple[int, float], ...]:
    """``"32:0.003,64:0.005"`` -> ``((32, 0.003), (64, 0.005))``."""
    try:
        return tuple((int(b), float(lr)) for b, lr in (p.split(":") for p in text.split(",")))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected batch:lr pairs such as "
                                         "32:0.003,64:0.005") from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--variants", choices=("two", "all"), default="two")
    ap.add_argument("--grid", type=grid, default=GRID,
                    help="batch:lr pairs, comma-separated (default: %(default)s)")
    ap.add_argument("--out", default="bench/results/batch.json")
    args = ap.parse_args()
    params = load_params(args.params)
    variants = VARIANTS if args.variants == "two" else tuple(
        (p, m) for p in ("seen", "unseen") for m in params.train.modalities)
    scratch = Path(tempfile.mkdtemp(prefix="bench_batch-"))
    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{scratch}/mlflow.db"
    from hapticguide.pipeline import train  # after the store is chosen

    rows = []
    for protocol, modality in variants:
        for batch, lr in args.grid:
            tp = params.train.model_copy(update={
                "batch_size": batch, "lr": lr, "predictions_dir": str(scratch / "predictions"),
                "models_dir": str(scratch / "models")})
            start = time.perf_counter()
            res = train.run_train_stage(params.model_copy(update={"train": tp}), protocol,
                                        modality, progress=False)
            rows.append({
                "protocol": protocol, "modality": modality, "batch_size": batch, "lr": lr,
                "stage_seconds": round(time.perf_counter() - start, 1),
                "mean_best_val_loss": round(float(np.mean(
                    [r["best_val_loss"] for r in res.values()])), 7),
                "best_epochs": [r["best_epoch"] for r in res.values()],
                "stop_epochs": [r["stop_epoch"] for r in res.values()]})
            print(rows[-1], flush=True)
    write_results({"threads": params.train.threads, "seeds": params.train.seed_list,
                   "criterion": "mean best validation loss of the stage's models",
                   "runs": rows}, args.out)


if __name__ == "__main__":
    main()
