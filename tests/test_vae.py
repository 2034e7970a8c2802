"""Depth VAE (hapticguide.models.vae, hapticguide.models.vae_training) and the vae and
latents stages (hapticguide.pipeline.depth_latents) on tiny synthetic synced sessions."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from hapticguide.config import Params
from hapticguide.data.folds import iter_folds, validate_folds
from hapticguide.data.schema import POSE_COLUMNS, latents_schema, synced_schema
from hapticguide.io import latents_path, load_latents
from hapticguide.models import vae_training as vt
from hapticguide.models.vae import DepthVAE, encode_frames, scale_depth
from hapticguide.pipeline import depth_latents as dl

H, W = 48, 64
TICKS = 30
PARTICIPANTS = ("p01", "p02")
SESSIONS = ("s000", "s001", "s002")
NULL_EVERY = 7  # every 7th tick has no depth frame


def render(participant: int, session: int, tick: int, rng: np.random.Generator) -> np.ndarray:
    """A torso-like ellipse in front of a far wall, with invalid pixels (0)."""
    yy, xx = np.mgrid[0:H, 0:W]
    phase = 0.3 * tick + 1.7 * session + 0.9 * participant
    cx, cy = W / 2 + 14 * np.sin(phase), H / 2 + 6 * np.cos(0.7 * phase)
    ax, ay = 10 + 2 * participant, 14
    inside = ((xx - cx) / ax) ** 2 + ((yy - cy) / ay) ** 2 <= 1
    mm = np.where(inside, 1100 + 150 * np.cos(phase), 3800).astype(np.float64)
    mm += rng.normal(0, 15, mm.shape)
    frame = np.clip(mm, 1, 60000).astype(np.uint16)
    frame[rng.random((H, W)) < 0.05] = 0  # speckle dropouts
    frame[:, :3] = 0  # an invalid border column, as depth cameras have
    return frame


def write_session(root: Path, participant: str, session: str, frames: list[np.ndarray | None],
                  t0: int) -> Path:
    n = len(frames)
    t_ns = t0 + np.arange(n, dtype=np.int64) * 250_000_000
    depth_t = [None if f is None else int(t) + 7_000_000 for f, t in zip(frames, t_ns,
                                                                      strict=True)]
    meta = {"participant": participant, "session": session, "source": "sim", "raw_file": "",
            "tick_hz": "4.0", "depth_width": W, "depth_height": H}
    schema = synced_schema(W, H, meta)
    cols = {"t_ns": t_ns, "segment": np.zeros(n, np.int32),
            **{c: np.zeros(n) for c in POSE_COLUMNS}, "v_l": np.zeros(n), "v_r": np.zeros(n),
            "r_x": np.zeros(n), "r_y": np.zeros(n), "depth_t_ns": depth_t,
            "depth": [None if f is None else f.reshape(-1) for f in frames]}
    table = pa.table({k: pa.array(v, schema.field(k).type) for k, v in cols.items()},
                     schema=schema)
    path = root / participant / f"{session}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return path


def tiny_folds() -> dict:
    ids = [f"{p}/{s}" for p in PARTICIPANTS for s in SESSIONS]
    seen = []
    for k in range(3):
        test = [f"{p}/{SESSIONS[k]}" for p in PARTICIPANTS]
        val = [f"p01/{SESSIONS[(k + 1) % 3]}"]
        train = sorted(set(ids) - set(test) - set(val))
        seen.append({"protocol": "seen", "fold": k, "name": f"seen-{k}", "participant": None,
                     "train": train, "val": val, "test": test})
    unseen = []
    for k, held in enumerate(PARTICIPANTS):
        other = PARTICIPANTS[1 - k]
        unseen.append({"protocol": "unseen", "fold": k, "name": f"unseen-{k}",
                       "participant": held, "train": [f"{other}/s001", f"{other}/s002"],
                       "val": [f"{other}/s000"], "test": [f"{held}/{s}" for s in SESSIONS]})
    folds = {"format_version": 1, "seed": 7, "seen_folds": 3, "val_fraction": 0.15,
             "participants": list(PARTICIPANTS), "sessions": ids, "excluded": {},
             "protocols": {"seen": seen, "unseen": unseen}}
    validate_folds(folds)
    return folds


def with_paths(params: Params, root: Path, synced: Path, **vae) -> Params:
    return params.model_copy(update={
        "vae": params.vae.model_copy(update={"epochs": 2, "batch_size": 32, "threads": 1,
                                             "models_dir": str(root / "models" / "vae"),
                                             "latents_dir": str(root / "latents"), **vae}),
        "windows": params.windows.model_copy(update={"synced_dir": str(synced)}),
        "folds": params.folds.model_copy(update={"out": str(root / "folds.json")}),
    })


@pytest.fixture(scope="module")
def world(real_params: Params, tmp_path_factory: pytest.TempPathFactory):
    """Synthetic sessions, folds, an MLflow store, and the unseen protocol's stages run once."""
    root = tmp_path_factory.mktemp("vae")
    synced = root / "synced"
    rng = np.random.default_rng(0)
    truth: dict[str, np.ndarray] = {}
    for pi, p in enumerate(PARTICIPANTS):
        for si, s in enumerate(SESSIONS):
            frames = [None if t % NULL_EVERY == 3 else render(pi, si, t, rng)
                      for t in range(TICKS)]
            write_session(synced, p, s, frames, t0=10**18 + (pi * 3 + si) * 3600 * 10**9)
            truth[f"{p}/{s}"] = np.stack([f for f in frames if f is not None])
    folds = tiny_folds()
    (root / "folds.json").write_text(json.dumps(folds))
    params = with_paths(real_params, root, synced)
    spy: dict[str, list] = {"train": [], "val": []}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'm.db'}")
        mp.chdir(root)  # MLflow artifacts (mlruns/) land in the temp folder, not the repo
        real_fit = dl.fit_vae

        def spy_fit(train_frames, val_frames, **kw):
            spy["train"].append(train_frames.copy())
            spy["val"].append(val_frames.copy())
            return real_fit(train_frames, val_frames, **kw)

        mp.setattr(dl, "fit_vae", spy_fit)
        stale = Path(params.vae.models_dir) / "unseen" / "fold-7.pt"
        other = Path(params.vae.models_dir) / "seen" / "fold-0.pt"
        for f in (stale, other):
            f.parent.mkdir(parents=True)
        stale.write_bytes(b"old")
        other.write_bytes(b"other protocol")
        vae = dl.run_vae_stage(params, "unseen", progress=False)
        mp.setattr(dl, "fit_vae", real_fit)
        latents = dl.run_latents_stage(params, "unseen", progress=False)
        yield {"root": root, "synced": synced, "params": params, "folds": folds,
               "truth": truth, "vae": vae, "latents": latents, "spy": spy, "mp": mp,
               "stale": stale, "other": other}


def frame_hashes(frames: np.ndarray) -> set[str]:
    return {hashlib.sha1(f.tobytes()).hexdigest() for f in frames}


# --------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------


def test_scale_depth_invalid_zero_valid_in_unit_interval():
    mm = np.array([[[0, 1, 1000, 4500, 9000, 65535]]], dtype=np.uint16)
    x, mask = scale_depth(mm, 4500)
    assert x.dtype == torch.float32 and x.shape == (1, 1, 1, 6)
    assert mask[0, 0, 0].tolist() == [False, True, True, True, True, True]
    v = x[0, 0, 0]
    assert v[0].item() == 0.0
    assert torch.all((v[1:] > 0) & (v[1:] <= 1))
    assert v[1].item() == pytest.approx(1 - 1 / 4500)  # near = bright
    assert v[2].item() == pytest.approx(1 - 1000 / 4500)
    assert v[3].item() == v[4].item() == v[5].item() == pytest.approx(0.02)  # far: clipped


def test_masked_loss_ignores_invalid_pixels():
    rng = np.random.default_rng(1)
    frames = np.stack([render(0, 0, t, rng) for t in range(4)])
    x, mask = scale_depth(frames, 4500)
    assert (~mask).any()
    torch.manual_seed(0)
    model = DepthVAE(H, W).eval()
    out = model(x)
    base = DepthVAE.loss(x, mask, out, beta=1.0)
    noisy = out._replace(recon=torch.where(mask, out.recon, torch.rand_like(out.recon)))
    again = DepthVAE.loss(x, mask, noisy, beta=1.0)
    assert again.loss.item() == base.loss.item() and again.recon.item() == base.recon.item()
    changed = out._replace(recon=torch.where(mask, torch.rand_like(out.recon), out.recon))
    assert DepthVAE.loss(x, mask, changed, beta=1.0).recon.item() != base.recon.item()
    # per-frame averages: a batch of the same frame twice has the loss of the frame once
    one = DepthVAE.loss(x[:1], mask[:1], model(x[:1]), beta=1.0)
    two = DepthVAE.loss(x[:1].repeat(2, 1, 1, 1), mask[:1].repeat(2, 1, 1, 1),
                        model(x[:1].repeat(2, 1, 1, 1)), beta=1.0)
    assert two.loss.item() == pytest.approx(one.loss.item(), rel=1e-6)


def test_odd_input_sizes_round_trip():
    model = DepthVAE(37, 50, latent_dim=3)
    out = model(torch.rand(2, 1, 37, 50))
    assert out.recon.shape == (2, 1, 37, 50) and out.mu.shape == (2, 3)
    assert DepthVAE.from_config(model.config()).config() == model.config()


def test_training_decreases_loss():
    rng = np.random.default_rng(2)
    frames = np.stack([render(t % 2, t % 3, t, rng) for t in range(96)])
    with vt.torch_settings(1):
        fit = vt.fit_vae(frames[:80], frames[80:], epochs=4, batch_size=16, lr=1e-3, beta=1.0,
                         latent_dim=5, max_depth_mm=4500, seed=3)
    train = [h["train_loss"] for h in fit.history]
    val = [h["val_loss"] for h in fit.history]
    assert train[-1] < 0.7 * train[0]
    assert min(val) < val[0]
    assert fit.selection == "val_loss" and fit.val_loss == min(val)
    assert fit.epoch == 1 + int(np.argmin(val))


def test_training_is_bit_identical_for_a_seed():
    """Without torch's deterministic switch: the CPU operators are deterministic already."""
    rng = np.random.default_rng(4)
    frames = np.stack([render(t % 2, t % 3, t, rng) for t in range(40)])
    fits = []
    with vt.torch_settings(2):
        assert not torch.are_deterministic_algorithms_enabled()
        for _ in range(2):
            fits.append(vt.fit_vae(frames[:32], frames[32:], epochs=2, batch_size=8, lr=1e-3,
                                   beta=1.0, latent_dim=5, max_depth_mm=4500, seed=5))
    one, two = (f.model.state_dict() for f in fits)
    assert all(torch.equal(one[k], two[k]) for k in one)
    assert fits[0].history == fits[1].history


# --------------------------------------------------------------------------------------
# the stages
# --------------------------------------------------------------------------------------


def test_load_frames_skips_null_depth_and_reads_keys(world):
    frames, keys = dl.load_frames(world["synced"], ["p02/s001", "p01/s000"])
    per = TICKS - len(range(3, TICKS, NULL_EVERY))
    assert frames.dtype == np.uint16 and frames.shape == (2 * per, H, W)
    assert keys.column_names == ["participant", "session", "t_ns", "depth_t_ns"]
    assert keys["session"].to_pylist() == ["s000"] * per + ["s001"] * per
    np.testing.assert_array_equal(frames[:per], world["truth"]["p01/s000"])
    assert (np.asarray(keys["depth_t_ns"]) - np.asarray(keys["t_ns"]) == 7_000_000).all()
    with pytest.raises(FileNotFoundError, match="p09/s000"):
        dl.load_frames(world["synced"], ["p09/s000"])


def test_vae_never_sees_test_sessions(world):
    folds = list(iter_folds(world["folds"], "unseen"))
    assert len(world["spy"]["train"]) == len(folds)
    for fold, seen_train, seen_val in zip(folds, world["spy"]["train"], world["spy"]["val"],
                                          strict=True):
        expected, keys = dl.load_frames(world["synced"], fold.train)
        np.testing.assert_array_equal(seen_train, expected)
        assert set(keys["participant"].to_pylist()) == {fold.train[0].split("/")[0]}
        test = np.concatenate([world["truth"][s] for s in fold.test])
        assert not frame_hashes(test) & (frame_hashes(seen_train) | frame_hashes(seen_val))
        ckpt = torch.load(dl.vae_path(world["params"].vae.models_dir, "unseen", fold.fold),
                          weights_only=True)
        assert ckpt["train_sessions"] == sorted(fold.train)
        assert ckpt["frames"]["train"] == len(expected)


def test_checkpoint_format_and_bit_exact_latents(world):
    vp = world["params"].vae
    assert world["stale"].exists() is False  # a fold that no longer exists
    assert world["other"].read_bytes() == b"other protocol"  # the other protocol untouched
    frames, frame_keys = dl.load_frames(world["synced"], world["folds"]["sessions"])
    for fold in (0, 1):
        path = dl.vae_path(vp.models_dir, "unseen", fold)
        assert not path.with_name(path.name + ".tmp").exists()
        ckpt = torch.load(path, weights_only=True)
        assert {"state_dict", "config", "epoch", "val_loss"} <= set(ckpt)
        assert ckpt["config"] == {"height": H, "width": W, "latent_dim": vp.latent_dim,
                                  "channels": [16, 32, 64], "max_depth_mm": vp.max_depth_mm}
        assert 1 <= ckpt["epoch"] <= vp.epochs and np.isfinite(ckpt["val_loss"])
        model = DepthVAE.from_config(ckpt["config"])
        model.load_state_dict(ckpt["state_dict"])
        z_file, keys = load_latents(latents_path(vp.latents_dir, "unseen", fold))
        with vt.torch_settings(1):
            z = encode_frames(model, frames)
        assert keys.to_pydict() == frame_keys.to_pydict()  # same rows, same order
        assert z.dtype == np.float32 and np.array_equal(z, z_file)


def test_latents_file_one_row_per_frame(world):
    vp = world["params"].vae
    n = sum(len(f) for f in world["truth"].values())
    assert world["latents"]["frames"] == n
    assert set(world["latents"]["files"]) == {"unseen-0", "unseen-1"}
    path = latents_path(vp.latents_dir, "unseen", 0)
    assert world["latents"]["files"]["unseen-0"] == str(path)
    assert path == Path(vp.latents_dir) / "unseen" / "fold-0.parquet"
    table = pq.read_table(path)
    assert table.schema.equals(latents_schema(vp.latent_dim), check_metadata=False)
    assert table.schema.field("z").type == pa.list_(pa.float32(), vp.latent_dim)
    assert table.num_rows == n
    ids = [f"{p}/{s}" for p, s in zip(table["participant"].to_pylist(),
                                      table["session"].to_pylist(), strict=True)]
    assert sorted(set(ids)) == sorted(world["folds"]["sessions"])
    keys = list(zip(ids, table["t_ns"].to_pylist(), strict=True))
    assert len(set(keys)) == n and keys == sorted(keys)
    z, _ = load_latents(path)
    assert z.shape == (n, vp.latent_dim) and np.isfinite(z).all()
    meta = table.schema.metadata
    assert meta[b"protocol"] == b"unseen" and meta[b"fold"] == b"0"


def test_same_seed_same_latents(world, tmp_path):
    again = with_paths(world["params"], tmp_path, world["synced"])
    dl.train_vae_fold(again, "unseen", 0, world["folds"])
    z2, _ = load_latents(dl.write_latents_fold(again, "unseen", 0, world["folds"]))
    z1, _ = load_latents(latents_path(world["params"].vae.latents_dir, "unseen", 0))
    assert np.array_equal(z1, z2)
    other = with_paths(world["params"], tmp_path / "b", world["synced"], seed=99)
    dl.train_vae_fold(other, "unseen", 0, world["folds"])
    z3, _ = load_latents(dl.write_latents_fold(other, "unseen", 0, world["folds"]))
    assert not np.array_equal(z1, z3)


def test_latents_refuse_a_vae_of_other_folds(world):
    folds = json.loads(json.dumps(world["folds"]))
    f0 = folds["protocols"]["unseen"][0]
    f0["train"], f0["val"] = ["p02/s000", "p02/s001"], ["p02/s002"]
    with pytest.raises(ValueError, match="rerun the vae stage"):
        dl.write_latents_fold(world["params"], "unseen", 0, folds)


def test_mlflow_runs_tagged_with_metrics_and_artifacts(world):
    import mlflow
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    exp = client.get_experiment_by_name("hapticguide")
    runs = client.search_runs([exp.experiment_id], filter_string=(
        "tags.kind = 'vae' and tags.role = 'fold' and tags.protocol = 'unseen' and "
        "attributes.status = 'FINISHED'"))
    by_fold = {r.data.tags["fold"]: r for r in runs if r.info.run_id in
               {f["run_id"] for f in world["vae"]["folds"]}}
    assert set(by_fold) == {"0", "1"}
    for r in by_fold.values():
        assert r.data.tags["modality"] == "D" and r.data.tags["stage"] == "vae@unseen"
        for m in ("test_recon_loss", "test_loss", "test_kl", "test_rmse_mm",
                  "selected_val_loss", "selected_epoch"):
            assert np.isfinite(r.data.metrics[m]), m
        for m in ("train_loss", "val_loss"):
            hist = client.get_metric_history(r.info.run_id, m)
            assert sorted(h.step for h in hist) == [1, 2]
        assert r.data.params["latent_dim"] == "5" and r.data.params["epochs"] == "2"
        names = {a.path for a in client.list_artifacts(r.info.run_id)}
        assert "reconstructions.png" in names
    for f in world["vae"]["folds"]:  # the model: raw mm frames -> latent mean, with signature
        info = mlflow.models.get_model_info(f["model_uri"])
        assert info.run_id == f["run_id"] and info.signature is not None
        assert tuple(info.signature.inputs.to_dict()[0]["tensor-spec"]["shape"]) == (-1, H, W)
        assert r.data.tags["mlflow.parentRunId"]
    parent = client.get_run(next(iter(by_fold.values())).data.tags["mlflow.parentRunId"])
    assert parent.data.tags["role"] == "parent" and parent.data.tags["kind"] == "vae"
    assert np.isfinite(parent.data.metrics["test_recon_loss_mean"])
    assert parent.data.metrics["folds"] >= 2


def test_training_without_depth_fails_clearly_and_marks_run_failed(world, tmp_path):
    from mlflow.tracking import MlflowClient

    synced = tmp_path / "synced"
    for s in SESSIONS:
        write_session(synced, "p05", s, [None] * 5, t0=0)
    ids = [f"p05/{s}" for s in SESSIONS]
    folds = {"protocols": {"seen": [{"protocol": "seen", "fold": 9, "name": "seen-9",
                                     "participant": None, "train": ids[:1], "val": ids[1:2],
                                     "test": ids[2:]}]}}
    params = with_paths(world["params"], tmp_path, synced)
    with pytest.raises(vt.DepthDataError, match="no depth frame"):
        dl.train_vae_fold(params, "seen", 9, folds)
    assert not dl.vae_path(params.vae.models_dir, "seen", 9).exists()
    client = MlflowClient()
    exp = client.get_experiment_by_name("hapticguide")
    runs = client.search_runs([exp.experiment_id], filter_string=(
        "tags.kind = 'vae' and tags.role = 'fold' and tags.protocol = 'seen' and "
        "tags.fold = '9'"))
    assert [r.info.status for r in runs] == ["FAILED"]
