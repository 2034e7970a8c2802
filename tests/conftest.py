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


@pytest.fixture(scope="session")
def tiny_rh_model(tiny_run, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A randomly initialised R+H model whose normalizer is fitted on the windows of the
    first tiny session (``tiny_run``)."""
    import torch

    from hapticguide.data.normalize import MinMaxNormalizer
    from hapticguide.data.windows import session_windows
    from hapticguide.models.gru import GRUConfig, ResidualGRU, save_gru
    from hapticguide.serving.replay import synced_ticks

    params, results = tiny_run
    _, table = synced_ticks(Path(results[0].path), params.ingest)
    sw = session_windows(table, 8, 12, 4)
    assert sw.t_ns.shape[0] > 0
    norm = MinMaxNormalizer().fit({"R": sw.R, "P": sw.P, "H": sw.vectors["H"][:, :8]})
    torch.manual_seed(0)
    config = {"modality": "RH", "n_robot": 5, "n_state": 5, "hidden": 16, "obs_steps": 8,
              "pred_steps": 12, "tick_hz": params.ingest.tick_hz, "groups": ["P", "H"]}
    out = tmp_path_factory.mktemp("model") / "rh.pt"
    save_gru(out, ResidualGRU(5, 5, 16), GRUConfig.from_dict(config), norm, {})
    return out


@pytest.fixture(scope="session")
def tiny_rd_model(tiny_run, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A randomly initialised R+D model and its VAE (latent size 5, at ``ingest.depth_size``):
    ``(checkpoint, vae)``; the D range is fitted on the VAE's latents of the first tiny
    session's frames."""
    import torch

    from hapticguide.data.features import feature_groups
    from hapticguide.data.normalize import MinMaxNormalizer
    from hapticguide.data.windows import session_windows
    from hapticguide.io import list_column
    from hapticguide.models.checkpoints import save_checkpoint
    from hapticguide.models.gru import GRUConfig, ResidualGRU, save_gru
    from hapticguide.models.vae import DepthVAE, encode_frames
    from hapticguide.serving.replay import synced_ticks

    params, results = tiny_run
    out = tmp_path_factory.mktemp("rd-model")
    w, h = params.ingest.depth_size
    torch.manual_seed(0)
    vae = DepthVAE(h, w, 5).eval()
    vae_path = save_checkpoint({"state_dict": vae.state_dict(), "config": vae.config()},
                               out / "vae.pt")
    _, table = synced_ticks(Path(results[0].path), params.ingest)
    frames, ok = list_column(table, "depth", (h, w), fill=0)
    sw = session_windows(table, 8, 12, 4)
    norm = MinMaxNormalizer({**feature_groups(), "D": tuple(f"z{i}" for i in range(5))})
    norm.fit({"R": sw.R, "P": sw.P, "H": sw.vectors["H"][:, :8],
              "D": encode_frames(vae, frames[ok])})
    config = {"modality": "RD", "n_robot": 5, "n_state": 8, "hidden": 16, "obs_steps": 8,
              "pred_steps": 12, "tick_hz": params.ingest.tick_hz, "groups": ["P", "D"]}
    save_gru(out / "rd.pt", ResidualGRU(5, 8, 16), GRUConfig.from_dict(config), norm, {})
    return out / "rd.pt", vae_path
