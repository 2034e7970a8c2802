"""Tiny synthetic synced sessions for the training and predictor tests.

2 participants x 3 sessions of 40 ticks, a person following the robot with a delay, with
the real synced schema; :func:`build_dataset` turns them into window shards, folds and
normalizers the way the pipeline does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from hapticguide.config import FoldParams, Params
from hapticguide.data.folds import make_folds, write_folds
from hapticguide.data.schema import synced_schema
from hapticguide.data.windows import build_windows, load_windows, sessions_with_windows
from hapticguide.geometry import wrap_angle
from hapticguide.pipeline.windows import write_normalizers

TICK_NS = 250_000_000
T0 = 1_700_000_000_000_000_000
OBS, PRED, HIST = 8, 12, 4
STEPS = OBS + PRED
DW, DH = 4, 3
TICKS = 40  # 40 - 4 - 20 + 1 = 17 windows per session
PARTICIPANTS = {"p01": 3, "p02": 5}  # participant -> following delay (ticks)
SESSIONS = ("s000", "s001", "s002")
GAP = {"p01/s001": (12, 16), "p02/s002": (20, 23)}  # ticks without haptic
EPOCHS = 2
HIDDEN = 8


def synced_table(participant: str, session: str, robot: np.ndarray, human: np.ndarray,
                 haptic: np.ndarray | None) -> pa.Table:
    """A synced session with the real schema; ``haptic`` NaN rows (or ``None``) -> null."""
    n = len(robot)
    t_ns = T0 + np.arange(n, dtype=np.int64) * TICK_NS
    haptic = np.full((n, 2), np.nan) if haptic is None else haptic
    h_ok = np.isfinite(haptic).all(axis=1)
    meta = {"participant": participant, "session": session, "source": "sim",
            "raw_file": "none", "tick_hz": 4.0, "depth_width": DW, "depth_height": DH}
    schema = synced_schema(DW, DH, meta)
    depth = pa.FixedSizeListArray.from_arrays(
        pa.array(np.ones(n * DW * DH, np.uint16), pa.uint16()), DW * DH)
    cols = [pa.array(t_ns, pa.int64()), pa.array(np.zeros(n, np.int32), pa.int32()),
            *(pa.array(robot[:, i], pa.float64()) for i in range(3)),
            *(pa.array(human[:, i], pa.float64()) for i in range(3)),
            pa.array(np.full(n, 0.35), pa.float64()), pa.array(np.full(n, 0.4), pa.float64()),
            pa.array(np.nan_to_num(haptic[:, 0]), pa.float64(), mask=~h_ok),
            pa.array(np.nan_to_num(haptic[:, 1]), pa.float64(), mask=~h_ok),
            pa.array(t_ns - 30_000_000, pa.int64()), depth]
    return pa.Table.from_arrays(cols, schema=schema)


def write_session(root: Path, table: pa.Table) -> None:
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    path = root / meta["participant"] / f"{meta['session']}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def following(n: int, delay: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot going straight then curving; the person walks its path ``delay`` ticks later.

    Haptic: the handle offset follows the person's lateral offset in the robot frame.
    """
    rng = np.random.default_rng(seed)
    m = n + delay
    turn = np.where(np.arange(m) < m // 2, 0.0, rng.choice([-1, 1]) * rng.uniform(0.05, 0.12))
    yaw = rng.uniform(-np.pi, np.pi) + np.cumsum(turn)
    speed = rng.uniform(0.3, 0.5)
    xy = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw)]) * speed / 4, axis=0)
    full = np.column_stack([xy, wrap_angle(yaw)])
    robot, human = full[delay:], full[:n].copy()
    human[:, :2] += rng.normal(0, 0.01, (n, 2))
    haptic = 0.05 * np.column_stack([np.cos(human[:, 2] - robot[:, 2]),
                                     np.sin(human[:, 2] - robot[:, 2])])
    return robot, human, haptic


def build_dataset(real_params: Params, root: Path, ticks: int = TICKS) -> Params:
    """Synced sessions of ``ticks`` ticks -> window shards -> folds -> normalizers; params
    pointing at them.

    Also writes the same sessions without any haptic to ``windows_nohaptic``.
    """
    for i, (p, delay) in enumerate(PARTICIPANTS.items()):
        for j, s in enumerate(SESSIONS):
            robot, human, haptic = following(ticks, delay, 10 * i + j)
            gap = GAP.get(f"{p}/{s}")
            if gap:
                haptic[gap[0]:gap[1]] = np.nan
            write_session(root / "synced", synced_table(p, s, robot, human, haptic))
            write_session(root / "synced_nohaptic", synced_table(p, s, robot, human, None))
    wp = real_params.windows.model_copy(update={
        "obs_steps": OBS, "pred_steps": PRED, "robot_history_steps": HIST,
        "synced_dir": str(root / "synced"), "out_dir": str(root / "windows")})
    build_windows(wp.model_copy(update={"synced_dir": str(root / "synced_nohaptic"),
                                        "out_dir": str(root / "windows_nohaptic")}))
    summary = build_windows(wp)
    fp = FoldParams(seed=7, seen_folds=2, val_fraction=0.15, out=str(root / "folds.json"),
                    norm_dir=str(root / "norm"))
    folds = make_folds(sessions_with_windows(summary), fp)
    write_folds(folds, fp.out)
    write_normalizers(fp, folds, load_windows(wp.out_dir))
    tp = real_params.train.model_copy(update={
        "max_epochs": EPOCHS, "patience": EPOCHS, "seeds": 1, "hidden": HIDDEN,
        "batch_size": 32, "threads": 1, "device": "cpu",
        "models_dir": str(root / "models"), "predictions_dir": str(root / "pred"),
        "report_dir": str(root / "training")})
    vp = real_params.vae.model_copy(update={"latents_dir": str(root / "latents"),
                                            "models_dir": str(root / "vae")})
    tk = real_params.tracking.model_copy(update={"journal_dir": str(root / "tracking")})
    return real_params.model_copy(update={"windows": wp, "folds": fp, "train": tp, "vae": vp,
                                          "tracking": tk})


