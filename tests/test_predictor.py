"""Serving a trained model: the compiled kernel, the streaming Predictor, the torch.export program.

The reference everywhere is the training code's own path (``fold_inputs`` ->
``ResidualGRU`` -> ``predict_world``) on the synthetic windows of
:mod:`synthetic_sessions`; models are randomly initialised (what is tested is that serving
computes the same function, not how good it is).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from synthetic_sessions import OBS, PRED, TICK_NS, build_dataset

from hapticguide import registry
from hapticguide.cli import main
from hapticguide.config import Params
from hapticguide.data.fold_inputs import fold_inputs, merge_normalizers, usable
from hapticguide.data.ingest.depth import downsample
from hapticguide.data.normalize import MinMaxNormalizer, norm_path
from hapticguide.data.windows import load_windows, window_arrays
from hapticguide.models.checkpoints import CheckpointError
from hapticguide.models.fold_model import predict_gaussian, predict_world
from hapticguide.models.gru import GRUConfig, ResidualGRU, load_gru, save_gru
from hapticguide.models.gru_kernel import GRUKernel
from hapticguide.models.vae import DepthVAE, encode_frames
from hapticguide.pipeline import tracking
from hapticguide.serving.depth_kernels import EncoderKernel, downsample_frame
from hapticguide.serving.export import EXTRA_FILE, check_export, export_checkpoint
from hapticguide.serving.predictor import Predictor, RobotPlan
from hapticguide.serving.replay import replay, ticks_of
from hapticguide.serving.ticks import Tick

TOL = 2e-5  # float32 network vs float32 network with reordered sums, in m / rad


@pytest.fixture(scope="module")
def dataset(real_params: Params, tmp_path_factory: pytest.TempPathFactory) -> Params:
    return build_dataset(real_params, tmp_path_factory.mktemp("predictor_data"))


def save_model(params: Params, modality: str, path: Path, seed: int = 0,
               gaussian: bool = False) -> Path:
    """A randomly initialised model of ``modality`` with fold seen-0's normalizer."""
    norm = MinMaxNormalizer.load(norm_path(params.folds.norm_dir, "seen", 0))
    groups = registry.variant(modality).groups
    if "D" in groups:
        lat = MinMaxNormalizer({"D": tuple(f"z{i}" for i in range(5))})
        lat.fit({"D": np.random.default_rng(0).normal(size=(10, 8, 5))})
        norm = merge_normalizers(norm, lat)
    n_state = sum(len(norm.features[g]) for g in groups)
    torch.manual_seed(seed)
    model = ResidualGRU(5, n_state, 8, gaussian)
    config = {"modality": modality, "n_robot": 5, "n_state": n_state, "hidden": 8,
              "obs_steps": OBS, "pred_steps": PRED, "tick_hz": 4.0,
              "groups": list(groups), "gaussian": gaussian}
    save_gru(path, model, GRUConfig.from_dict(config), norm, {})
    return path


@pytest.fixture(scope="module")
def rh_model(dataset: Params, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_model(dataset, "RH", tmp_path_factory.mktemp("model") / "rh.pt")


def session_ticks(params: Params, participant: str = "p01", session: str = "s000") -> list[Tick]:
    table = pq.read_table(Path(params.windows.synced_dir) / participant / f"{session}.parquet")
    return ticks_of(table)


def reference(params: Params, checkpoint: Path, modality: str) -> tuple[np.ndarray, object]:
    """World predictions of the training code on every window that has the modality."""
    wa = window_arrays(load_windows(params.windows.out_dir))
    model, _, norm = load_gru(checkpoint)
    wa = wa.select(usable(wa, modality, None))
    d = fold_inputs(wa, modality, norm, None)
    return predict_world(model, d, norm, torch.device("cpu")), wa


# --- the compiled kernel -----------------------------------------------------------------


@pytest.mark.parametrize("n_state", [3, 5, 10])
def test_kernel_equals_the_eager_model(n_state: int) -> None:
    torch.manual_seed(n_state)
    model = ResidualGRU(5, n_state, 64).eval()
    kernel = GRUKernel.from_model(model)
    g = torch.Generator().manual_seed(1)
    for _ in range(5):
        robot, state = torch.randn(OBS + PRED, 5, generator=g), torch.randn(OBS, n_state,
                                                                           generator=g)
        with torch.inference_mode():
            ref = model(robot[None], state[None], PRED)[0].numpy()
        got = kernel(robot.numpy(), state.numpy(), PRED)
        assert got.shape == (PRED, n_state)
        np.testing.assert_allclose(got, ref, atol=TOL, rtol=0)


def test_kernel_gives_the_gaussian_heads_outputs() -> None:
    torch.manual_seed(3)
    model = ResidualGRU(5, 5, 64, gaussian=True).eval()
    kernel = GRUKernel.from_model(model)
    assert kernel.gaussian and not GRUKernel.from_model(ResidualGRU(5, 5, 8)).gaussian
    robot, state = torch.randn(OBS + PRED, 5), torch.randn(OBS, 5)
    with torch.inference_mode():
        ref_out, ref_spread = model.predict(robot[None], state[None], PRED)
    out, spread = kernel.predict(robot.numpy(), state.numpy(), PRED)
    np.testing.assert_allclose(out, ref_out[0].numpy(), atol=TOL, rtol=0)
    np.testing.assert_allclose(spread, ref_spread[0].numpy(), atol=TOL, rtol=0)
    assert GRUKernel.from_model(ResidualGRU(5, 5, 8)).predict(
        robot.numpy(), state.numpy(), PRED)[1] is None


def test_kernel_rejects_inputs_of_the_wrong_shape() -> None:
    kernel = GRUKernel.from_model(ResidualGRU(5, 3, 8))
    with pytest.raises(ValueError, match="kernel expects"):
        kernel(np.zeros((OBS + PRED, 4)), np.zeros((OBS, 3)), PRED)


# --- the compiled depth work -------------------------------------------------------------


def random_depth(rng: np.random.Generator, shape: tuple[int, int], top: int) -> np.ndarray:
    """uint16 mm below ``top``, a random share of the pixels invalid (0)."""
    mm = rng.integers(0, top, shape).astype(np.uint16)
    mm[rng.random(shape) < rng.random()] = 0
    return mm


@pytest.mark.parametrize("size", [(64, 48), (32, 24), (128, 96), (16, 12), (60, 48)])
def test_compiled_downsampling_is_the_sync_stages_bit_for_bit(size: tuple[int, int]) -> None:
    """What serve makes of a frame is what sync makes of it: in whole blocks of up to 256
    pixels compiled, else (blocks of 1600 pixels at 16x12, 60x48 not tiling 640x480, float
    or big-endian pixels) ``downsample`` itself."""
    rng = np.random.default_rng(size[0])
    for top in (65536, 4500, 300, 1):
        mm = random_depth(rng, (480, 640), top)
        for frame in (mm, mm.astype(np.float32) * np.float32(1.001), mm.astype(">u2")):
            got = downsample_frame(frame, size)
            assert got.dtype == np.uint16 and got.shape == (size[1], size[0])
            np.testing.assert_array_equal(got, downsample(frame, size))


@pytest.mark.parametrize(("height", "width", "channels"),
                         [(48, 64, (16, 32, 64)), (3, 4, (8,)), (47, 63, (4, 8))])
def test_compiled_encoder_equals_the_vae(height: int, width: int,
                                         channels: tuple[int, ...]) -> None:
    """The latent mean of the compiled encoder is the VAE's to float32 rounding, for the
    stage's network, the tiny one of the tests and odd frame sizes."""
    torch.manual_seed(height)
    vae = DepthVAE(height, width, 5, channels).eval()
    frames = random_depth(np.random.default_rng(width), (6, height, width), 6000)
    kernel = EncoderKernel.from_model(vae)
    got = np.stack([kernel(f) for f in frames])
    np.testing.assert_allclose(got, encode_frames(vae, frames), atol=1e-6, rtol=1e-5)
    with pytest.raises(ValueError, match="encoder expects a frame of"):
        kernel(frames[0, 1:])


def test_each_frame_is_encoded_once(dataset: Params, tmp_path: Path) -> None:
    """serve encodes a frame when it arrives; the tick that uses it finds the latent."""
    net, config, norm = load_gru(save_model(dataset, "RD", tmp_path / "rd.pt"))
    pr = Predictor(net, config, norm, DepthVAE(3, 4, 5, (8,)))
    frame = random_depth(np.random.default_rng(0), (3, 4), 6000)
    z = pr.latent(frame)
    assert pr.latent(frame) is z
    copy = pr.latent(frame.copy())  # another frame with the same pixels
    assert copy is not z and np.array_equal(copy, z)


# --- the streaming predictor ---------------------------------------------------------------


def test_streamed_ticks_reproduce_the_training_predictions(dataset: Params,
                                                            rh_model: Path) -> None:
    """Every window of the session, predicted tick by tick, equals the batch path."""
    ref, wa = reference(dataset, rh_model, "RH")
    pr = Predictor.load(rh_model)
    ticks = session_ticks(dataset, "p01", "s000")
    records, acc = replay(pr, ticks)
    mine = wa.select((wa.participant == "p01") & (wa.session == "s000"))
    ref = ref[(wa.participant == "p01") & (wa.session == "s000")]
    # a window's last observed tick is where the predictor answers
    last_obs = {int(t): i for i, t in enumerate(mine.t_ns[:, OBS - 1])}
    matched = [r for r in records if ticks[r["index"]].t_ns in last_obs]
    assert len(matched) == len(mine) > 0
    for r in matched:
        i = last_obs[ticks[r["index"]].t_ns]
        np.testing.assert_allclose(r["prediction"].world, ref[i], atol=TOL, rtol=0)
        np.testing.assert_array_equal(r["prediction"].future_t_ns, mine.t_ns[i, OBS:])
        np.testing.assert_array_equal(r["true"], mine.human_world[i, OBS:])
    # every tick accounted for
    assert acc["ticks"] == len(ticks) == acc["predicted"] + acc["filling_history"] + \
        acc["no_recorded_future"] + sum(acc["rejected"].values())


def test_a_gaussian_model_streams_the_training_covariances(
        dataset: Params, tmp_path: Path) -> None:
    """A Gaussian-head checkpoint, served tick by tick, gives the world covariances and
    heading SDs the training code writes (:func:`predict_gaussian`); a point model none."""
    path = save_model(dataset, "RH", tmp_path / "gauss.pt", seed=4, gaussian=True)
    wa = window_arrays(load_windows(dataset.windows.out_dir))
    model, _, norm = load_gru(path)
    wa = wa.select(usable(wa, "RH", None) & (wa.participant == "p01")
                   & (wa.session == "s000"))
    _, ref_cov, ref_yaw = predict_gaussian(model, fold_inputs(wa, "RH", norm, None), norm,
                                           torch.device("cpu"))
    ticks = session_ticks(dataset, "p01", "s000")
    records, _ = replay(Predictor.load(path), ticks)
    last_obs = {int(t): i for i, t in enumerate(wa.t_ns[:, OBS - 1])}
    matched = [r for r in records if ticks[r["index"]].t_ns in last_obs]
    assert len(matched) == len(wa) > 0
    for r in matched:
        i = last_obs[ticks[r["index"]].t_ns]
        pr = r["prediction"]
        np.testing.assert_allclose(pr.cov, ref_cov[i], rtol=1e-4, atol=1e-9)
        np.testing.assert_allclose(pr.yaw_sd, ref_yaw[i], rtol=1e-4)
    point = replay(Predictor.load(save_model(dataset, "RH", tmp_path / "p.pt")), ticks)[0]
    assert all(r["prediction"].cov is None for r in point)


def test_first_prediction_needs_obs_plus_one_contiguous_ticks(dataset: Params,
                                                               rh_model: Path) -> None:
    pr = Predictor.load(rh_model)
    ticks = session_ticks(dataset)
    ready = [pr.push(t) for t in ticks[:OBS + 1]]
    assert ready == [False] * OBS + [True]
    with pytest.raises(RuntimeError, match="contiguous ticks"):
        Predictor.load(rh_model).predict(RobotPlan(np.zeros((PRED, 3)), np.zeros((PRED, 2))))


def _with(t: Tick, **changes) -> Tick:
    return Tick(**{**t.__dict__, **changes})


@pytest.mark.parametrize("problem", ["gap", "clock jump", "non-finite", "missing haptic"])
def test_a_broken_stream_restarts_the_history(dataset: Params, rh_model: Path,
                                             problem: str) -> None:
    """After a break, predictions only use ticks after it (= a fresh predictor's)."""
    ticks = session_ticks(dataset, "p02", "s000")
    k = OBS + 3
    if problem == "gap":  # the stream stalls for one second: later ticks come late
        ticks = ticks[:k] + [_with(t, t_ns=t.t_ns + 4 * TICK_NS) for t in ticks[k:]]
    elif problem == "clock jump":
        ticks = ticks[:k] + [_with(t, t_ns=t.t_ns - 100 * TICK_NS) for t in ticks[k:]]
    elif problem == "non-finite":
        ticks[k] = _with(ticks[k], human=np.array([np.nan, 0.0, 0.0]))
    else:
        ticks[k] = _with(ticks[k], vectors={**ticks[k].vectors, "H": None})
    restarted = k if problem in ("gap", "clock jump") else k + 1  # first tick of the new history
    pr = Predictor.load(rh_model)
    states = [pr.push(t) for t in ticks[: restarted + OBS + 1]]
    assert not any(states[k: restarted + OBS])  # no prediction until the history refills
    assert states[restarted + OBS]
    counter = pr.breaks if problem in ("gap", "clock jump") else pr.rejected
    assert dict(counter) == {problem: 1}
    fresh = Predictor.load(rh_model)
    for t in ticks[restarted: restarted + OBS + 1]:
        fresh.push(t)
    plan = RobotPlan(np.zeros((PRED, 3)), np.full((PRED, 2), 0.4))
    np.testing.assert_array_equal(pr.predict(plan).world, fresh.predict(plan).world)


def test_bad_plans_and_a_depth_model_without_vae_are_refused(dataset: Params, rh_model: Path,
                                                            tmp_path: Path) -> None:
    pr = Predictor.load(rh_model)
    for t in session_ticks(dataset)[:OBS + 1]:
        pr.push(t)
    with pytest.raises(ValueError, match="robot plan must hold 12 ticks"):
        pr.predict(RobotPlan(np.zeros((PRED - 1, 3)), np.zeros((PRED - 1, 2))))
    with pytest.raises(ValueError, match="NaN"):
        pr.predict(RobotPlan(np.full((PRED, 3), np.nan), np.zeros((PRED, 2))))
    rd = save_model(dataset, "RD", tmp_path / "rd.pt")
    with pytest.raises(ValueError, match="VAE checkpoint"):
        Predictor.load(rd)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        Predictor.load(tmp_path / "missing.pt")


def test_loads_from_an_mlflow_artifact_uri(dataset: Params, rh_model: Path, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import mlflow

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/m.db")
    mlflow.set_tracking_uri(tracking.tracking_uri())
    exp = mlflow.create_experiment("t", artifact_location=(tmp_path / "art").as_uri())
    with mlflow.start_run(experiment_id=exp) as run:
        mlflow.log_artifact(str(rh_model), artifact_path="checkpoint")
    uri = f"runs:/{run.info.run_id}/checkpoint/{rh_model.name}"
    plan = RobotPlan(np.zeros((PRED, 3)), np.full((PRED, 2), 0.4))
    out = []
    for source in (rh_model, uri):
        pr = Predictor.load(source)
        for t in session_ticks(dataset)[:OBS + 1]:
            pr.push(t)
        out.append(pr.predict(plan).world)
    np.testing.assert_array_equal(out[0], out[1])


# --- torch.export --------------------------------------------------------------------------


@pytest.mark.parametrize(("modality", "gaussian"), [("R", False), ("RH", False),
                                                  ("RH", True)])
def test_export_matches_the_eager_model(dataset: Params, tmp_path: Path, modality: str,
                                        gaussian: bool) -> None:
    """The export's pose (and, with the head, its covariances and heading SDs) equal the
    training code's path."""
    ckpt = save_model(dataset, modality, tmp_path / f"{modality}.pt", seed=3,
                      gaussian=gaussian)
    out = export_checkpoint(ckpt, tmp_path / f"{modality}.pt2")
    wa = window_arrays(load_windows(dataset.windows.out_dir))
    wa = wa.select(usable(wa, modality, None))
    parts = {"P": wa.P[:, :OBS], "H": wa.vectors["H"][:, :OBS]}
    state = np.concatenate([parts[g] for g in registry.variant(modality).groups], axis=-1)
    assert check_export(out, ckpt, wa.R, state) < TOL
    outputs = torch.export.load(out).module()(torch.zeros(3, OBS + PRED, 5),
                                               torch.zeros(3, OBS, state.shape[-1]))
    if gaussian:
        _, cov, yaw_sd = outputs
        assert cov.shape == (3, PRED, 2, 2) and yaw_sd.shape == (3, PRED)
        assert (torch.linalg.eigvalsh(cov) > 0).all() and (yaw_sd > 0).all()
    else:
        assert outputs.shape == (3, PRED, 3)
    extra = {EXTRA_FILE: ""}
    torch.export.load(out, extra_files=extra)
    meta = json.loads(extra[EXTRA_FILE])
    assert meta["config"]["modality"] == modality and "R" in meta["normalizer"]["groups"]


@pytest.mark.parametrize("content", [b"garbage\n", "dict", "mismatch"])
def test_a_file_that_is_not_a_checkpoint_gives_one_line(rh_model: Path, tmp_path: Path,
                                                         capsys, content) -> None:
    """Predictor.load, export and predict name the file and what was expected."""
    bad = tmp_path / "bad.pt"
    if content == "dict":
        torch.save({"weights": [1, 2]}, bad)
    elif content == "mismatch":  # a real checkpoint whose weights belong to another size
        ckpt = torch.load(rh_model, weights_only=True)
        ckpt["config"] = {**ckpt["config"], "hidden": ckpt["config"]["hidden"] * 2}
        torch.save(ckpt, bad)
    else:
        bad.write_bytes(content)
    with pytest.raises(CheckpointError, match=r"bad\.pt: .*(not a hapticguide GRU checkpoint"
                                              r"|weights do not match)"):
        Predictor.load(bad)
    for argv in (["export", str(bad), "--out", str(tmp_path / "m.pt2")],
                 ["predict", str(tmp_path / "none.mcap"), "--model", str(bad),
                  "--out", str(tmp_path / "o.mcap")]):
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(bad) in err, err


# --- adaptation to a new user --------------------------------------------------------------


def test_adaptation_windows_are_the_training_windows(dataset: Params, rh_model: Path) -> None:
    """The samples Predictor.adapt learns from are the window shards' own inputs."""
    pred = Predictor.load(rh_model)
    samples, breaks, rejected = pred.adaptation_windows(session_ticks(dataset, "p02", "s000"))
    assert not breaks and not rejected
    wa = window_arrays(load_windows(dataset.windows.out_dir))
    wa = wa.select(wa.session_id == "p02/s000")
    _, _, norm = load_gru(rh_model)
    d = fold_inputs(wa, "RH", norm, None)
    row = {t: i for i, t in enumerate(samples.t_ns[:, 0].tolist())}
    idx = [row[t] for t in wa.t_ns[:, 0].tolist()]  # every shard window is a sample
    assert len(idx) == len(wa) > 0
    np.testing.assert_allclose(samples.robot[idx], d.robot, atol=1e-12)
    np.testing.assert_allclose(samples.state[idx], d.state, atol=1e-12)
    np.testing.assert_allclose(samples.target[idx], d.target, atol=1e-12)


def test_adapt_is_never_worse_on_the_held_back_ticks(dataset: Params, rh_model: Path) -> None:
    ticks = session_ticks(dataset, "p02", "s000") + [
        t.__class__(**{**t.__dict__, "t_ns": t.t_ns + 41 * TICK_NS})  # a later run, after a gap
        for t in session_ticks(dataset, "p02", "s001")]
    ticks[35] = ticks[35].__class__(**{**ticks[35].__dict__, "human": np.full(3, np.nan)})
    pred = Predictor.load(rh_model)
    before = pred.kernel
    a = pred.adapt(ticks, layers="all", max_steps=20, lr=0.01, seed=1)
    assert a.rejected == {"non-finite": 1} and a.breaks == {"gap": 1}
    assert a.val_loss_after <= a.val_loss_before
    assert a.train_windows > 0 and a.val_windows > 0
    assert (pred.kernel is not before) == a.adopted == (a.best_step > 0)
    samples, _, _ = pred.adaptation_windows(ticks)
    assert a.val_windows == round(0.25 * len(samples.target))
    assert a.train_windows + a.val_windows < len(samples.target)  # some straddle the cut
    assert not (samples.t_ns == ticks[35].t_ns).any()  # no window holds the NaN tick
    assert len(samples.target) == (35 - OBS - PRED) + (40 - OBS - PRED)
    with pytest.raises(ValueError, match="at least 2 windows"):
        Predictor.load(rh_model).adapt(ticks[:OBS + PRED + 1])
