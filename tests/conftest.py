"""Shared fixtures: the real ``params.yaml`` shrunk to a tiny, fast simulation profile."""

from __future__ import annotations

from pathlib import Path

import pytest

from hapticguide.config import Params, load_params
from hapticguide.sim.calibration import run_calibration
from hapticguide.sim.simulate import SessionResult, run_simulation

PARAMS_YAML = Path(__file__).parents[1] / "params.yaml"


def tiny_profile(params: Params, root: Path) -> Params:
    """``params`` with 2 participants x 2 sessions of 6-8 s, one worker, outputs in ``root``."""
    sim = params.sim.model_copy(
        update={
            "participants": ["p01", "p02"],
            "sessions_per_participant": 2,
            "duration_s": (6.0, 8.0),
            "workers": 1,
            "out_dir": str(root / "raw" / "sim"),
        }
    )
    calibration = params.calibration.model_copy(
        update={
            "truth_file": str(root / "sim_truth.parquet"),
            "report_json": str(root / "reports" / "sim_calibration.json"),
        }
    )
    return params.model_copy(update={"sim": sim, "calibration": calibration})


@pytest.fixture(autouse=True)
def _restore_torch_globals():
    """Stages set torch's thread count and deterministic mode process-wide."""
    import torch

    threads, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    yield
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(det)


@pytest.fixture(scope="session")
def real_params() -> Params:
    """The project's real, validated ``params.yaml``."""
    return load_params(PARAMS_YAML)


@pytest.fixture(scope="session")
def tiny_params(real_params: Params, tmp_path_factory: pytest.TempPathFactory) -> Params:
    """Real parameters with a tiny profile whose outputs live in a session temp folder."""
    return tiny_profile(real_params, tmp_path_factory.mktemp("tiny"))


@pytest.fixture(scope="session")
def tiny_run(tiny_params: Params) -> tuple[Params, list[SessionResult]]:
    """The tiny profile simulated (and its truth calibrated) once: ``(params, results)``."""
    results = run_simulation(tiny_params, progress=False)
    run_calibration(tiny_params)
    return tiny_params, results
