"""One of two processes logging to the same SQLite store at once (tests/test_tracking.py).

Usage: ``python mlflow_writer.py WORKSPACE NAME RUNS``: from a fresh store, creates the
experiment (both writers race for it), a parent and RUNS fold runs of 200 metrics each.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from hapticguide.pipeline import tracking
from hapticguide.pipeline.stage_identity import StageIdentity


def main(workspace: str, name: str, runs: int) -> None:
    os.chdir(workspace)
    ident = StageIdentity(stage=f"writer-{name}", params={"name": name}, deps={},
                          code_paths=(), commit="test")
    parent = tracking.parent_run("writer", "seen", name, ident)
    for fold in range(runs):
        with tracking.fold_run(parent, "writer", "seen", name, fold, ident, {"fold": fold}):
            import mlflow

            for step in range(200):
                mlflow.log_metric("loss", 1.0 / (step + 1), step=step)
    tracking.update_parent(parent, ["test_loss"])
    Path(workspace, f"{name}.done").write_text("ok\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
