"""Choose the GRU's batch size: wall time and validation loss of whole train stages.

Usage: ``python bench/bench_batch.py [--variants all] [--grid 32:0.003,64:0.005]
[--out bench/results/batch.json]`` from a workspace where ``dvc repro`` has run up to the
latents (it reads the window shards and latents); ``--smoke``: one train stage (``seen``
R, batch 32) of 2 epochs on a tiny synthetic data set built in a temporary folder
(``bench/scratch.py``).

The batch size is not in the paper. For each (batch, learning rate) of the grid, the
``train`` stage of each variant (by default two, ``seen`` R and ``unseen`` R+H; ``all``:
every protocol and modality of ``train.modalities``) runs as the pipeline runs it (every
fold, early stopping, the learning-rate schedule), and the figures are the
stage's wall time and its models' mean best **validation** loss: test metrics play no
part in the choice. A larger batch runs more windows per second
(``bench/results/train.json``) but takes fewer steps per epoch, so it needs more epochs;
which wins is what this measures. Models, predictions and MLflow runs (store and
artifacts) go to a scratch folder. Without window shards or folds the script exits
non-zero and writes nothing.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scratch
from results_file import bench_parser, parse, require_inputs, write_results

from hapticguide.config import Params, load_params

GRID = ((32, 0.003), (64, 0.003), (64, 0.005), (128, 0.005))
VARIANTS = (("seen", "R"), ("unseen", "RH"))
SMOKE_GRID, SMOKE_VARIANTS = ((32, 0.003),), (("seen", "R"),)
#: the ``train`` section's output folders (those it has), all sent to the scratch folder
STAGE_OUTPUTS = ("models_dir", "predictions_dir", "report_dir")


def grid(text: str) -> tuple[tuple[int, float], ...]:
    """``"32:0.003,64:0.005"`` -> ``((32, 0.003), (64, 0.005))``."""
    try:
        return tuple((int(b), float(lr)) for b, lr in (p.split(":") for p in text.split(",")))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected batch:lr pairs such as "
                                         "32:0.003,64:0.005") from None


def scratch_store(root: Path) -> None:
    """Point MLflow at a new store in ``root``, with the experiment's artifacts there too
    (the stage would otherwise create it with artifacts in the repository's ``mlruns``)."""
    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{root}/mlflow.db"
    from mlflow.tracking import MlflowClient

    from hapticguide.pipeline import tracking

    MlflowClient().create_experiment(tracking.EXPERIMENT, tags=tracking.EXPERIMENT_KIND,
                                     artifact_location=(root / "mlruns").as_uri())


def stage_runs(params: Params, variants: Sequence[tuple[str, str]],
               pairs: Sequence[tuple[int, float]], root: Path) -> list[dict]:
    """One ``train`` stage per variant and (batch, lr), its outputs under ``root``."""
    require_inputs({"window shards": Path(params.windows.out_dir),
                    "folds": Path(params.folds.out)},
                   "run dvc repro up to the latents, or use --smoke")
    scratch_store(root)
    from hapticguide.pipeline import train  # after the store is chosen

    outputs = {k: str(root / k) for k in STAGE_OUTPUTS}
    # the run journals too: the workspace's are the DVC outputs of its own train stages
    tracked = params.tracking.model_copy(update={"journal_dir": str(root / "tracking")})
    rows = []
    for protocol, modality in variants:
        for batch, lr in pairs:
            tp = params.train.model_copy(update={"batch_size": batch, "lr": lr, **outputs})
            start = time.perf_counter()
            res = train.run_train_stage(params.model_copy(update={"train": tp,
                                                                  "tracking": tracked}),
                                        protocol, [modality], progress=False)
            # the point models' validation MSE: the Gaussian heads' NLL is another loss
            res = {key: r for key, r in res.items() if key[0] == modality}
            rows.append({
                "protocol": protocol, "modality": modality, "batch_size": batch, "lr": lr,
                "stage_seconds": round(time.perf_counter() - start, 1),
                "mean_best_val_loss": round(float(np.mean(
                    [r["best_val_loss"] for r in res.values()])), 7),
                "best_epochs": [r["best_epoch"] for r in res.values()],
                "stop_epochs": [r["stop_epoch"] for r in res.values()]})
            print(rows[-1], flush=True)
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--variants", choices=("two", "all"), default="two")
    ap.add_argument("--grid", type=grid, default=GRID,
                    help="batch:lr pairs, comma-separated (default: %(default)s)")
    args = parse(ap, argv, "batch")
    params = load_params(args.params)
    variants = VARIANTS if args.variants == "two" else tuple(
        (p, m) for p in ("seen", "unseen") for m in params.train.modalities)
    if not args.smoke:
        rows = stage_runs(params, variants, args.grid,
                          Path(tempfile.mkdtemp(prefix="bench_batch-")))
    else:
        with tempfile.TemporaryDirectory(prefix="bench_batch-") as tmp:
            params = scratch.tiny_workspace(params, Path(tmp) / "data")
            rows = stage_runs(params, SMOKE_VARIANTS, SMOKE_GRID, Path(tmp))
    write_results({"threads": params.train.threads, "seeds": params.train.seed_list,
                   "criterion": "mean best validation loss of the stage's models",
                   "runs": rows}, args, params, ("train", "windows", "folds", "vae"),
                  threads=(params.train.threads,))


if __name__ == "__main__":
    main()
