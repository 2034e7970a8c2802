"""Benchmark: are the feet visible at the VAE's input size, and what does a larger size cost?

Usage: ``python bench/bench_depth_visibility.py [--out bench/results/depth_visibility.json]``;
``--smoke``: one participant's 6 s session, the VAE epoch on 64 frames on one thread.

On simulated walks of the default profile (one session per participant, a frame every
0.5 s once walking), the camera's frames are rendered twice: the whole scene, and the
empty room with only the feet. A pixel belongs to a foot where the foot is nearer than the
room and is what the camera sees. For each candidate ``ingest.depth_size`` the foot mask
is area-averaged like the pipeline's downsampling; a cell "shows a foot" when more than
half of it is foot. Figures: feet cells per frame, the share of frames in which a foot
fills at least one cell, and the cost of one VAE epoch on 2,000 frames at that size
(``vae.threads`` threads), the price of a larger input.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import scratch
from results_file import bench_parser, parse, write_results

from hapticguide.config import Params, load_params
from hapticguide.models.vae_training import fit_vae, torch_settings
from hapticguide.sim.depth import BodyState, DepthCamera
from hapticguide.sim.intent import PersonNoise
from hapticguide.sim.participants import draw_participant, seed_sequence
from hapticguide.sim.physics import physics_steps, simulate_truth
from hapticguide.sim.recorder import SessionRecorder
from hapticguide.sim.simulate import session_person, session_robot_rng

SIZES = ((16, 12), (32, 24), (64, 48), (128, 96))
VAE_FRAMES, SMOKE_VAE_FRAMES = 2000, 64


def foot_masks(params: Params, participant: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Foot masks and rendered frames (mm) of one simulated session, every 0.5 s."""
    sim = params.sim
    person = session_person(params, draw_participant(participant, sim.population, sim.seed), 0)
    rng, duration = session_robot_rng(params, participant, 0)
    noise = PersonNoise.draw(np.random.default_rng(seed_sequence(sim.seed, participant, 2, 0)),
                             physics_steps(sim, duration))
    tr = simulate_truth(sim, person, duration, rng, noise)
    rec = SessionRecorder(sim, person, tr, np.random.default_rng(0), 0)
    cam: DepthCamera = rec.camera
    masks, frames = [], []
    for k in range(round(3.0 * sim.physics_hz), len(tr.t), round(0.5 * sim.physics_hz)):
        body = BodyState(x=tr.torso[k, 0], y=tr.torso[k, 1], yaw=tr.torso[k, 2],
                         lean_m=tr.lean[k], shoulder=tuple(tr.shoulder[k]),
                         hand=tuple(tr.hand[k]), feet=(tuple(tr.feet[k, 0]), tuple(tr.feet[k, 1])))
        robot = tuple(tr.robot[k])
        full = cam.render_clean(robot, body, rec.shape)
        room = cam.render_clean(robot, None, rec.shape)
        feet = cam.render_clean(robot, body, rec.shape, parts=lambda n: n.startswith("foot"))
        masks.append((feet < room - 0.005) & (np.abs(feet - full) < 0.005))
        frames.append(cam.render(robot, body, rec.shape, np.random.default_rng(k)))
    return masks, frames


def vae_epoch_s(frames: np.ndarray, size: tuple[int, int], params: Params, n: int) -> float:
    """Seconds of one VAE epoch on ``n`` frames (``frames`` repeated) downsampled to ``size``,
    validated on a tenth of them."""
    small = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])
    reps = np.resize(small, (n, *small.shape[1:]))
    vp = params.vae
    with torch_settings(vp.threads):
        t = time.perf_counter()
        fit_vae(reps, reps[:n // 10], epochs=1, batch_size=vp.batch_size, lr=vp.lr,
                beta=vp.beta, latent_dim=vp.latent_dim, max_depth_mm=vp.max_depth_mm, seed=0)
        return time.perf_counter() - t


def visibility(params: Params, vae_frames: int) -> dict:
    """The figures (module docstring) of one session per participant of ``params``."""
    masks, frames = [], []
    for p in params.sim.participants:
        m, f = foot_masks(params, p)
        masks += m
        frames += f
    full = np.stack(masks).astype(np.float32)
    sizes = {}
    for w, h in SIZES:
        share = np.stack([cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA) for m in full])
        cells = (share > 0.5).sum(axis=(1, 2))
        sizes[f"{w}x{h}"] = {
            "foot_cells_per_frame": round(float(cells.mean()), 2),
            "frames_with_a_foot_cell": round(float((cells > 0).mean()), 3),
            f"vae_epoch_s_{vae_frames}_frames": round(
                vae_epoch_s(np.stack(frames), (w, h), params, vae_frames), 2),
        }
    return {
        "frames": len(masks),
        "foot_pixels_per_frame_640x480": round(float(full.sum(axis=(1, 2)).mean()), 1),
        "chosen_depth_size": list(params.ingest.depth_size),
        "sizes": sizes,
    }


def smoke_profile(params: Params, root: Path) -> Params:
    """One participant, a 6 s session, the VAE on one thread."""
    params = scratch.sim_profile(params, root, participants=params.sim.participants[:1],
                                 duration_s=scratch.SMOKE_SESSION_S)
    return params.model_copy(update={"vae": params.vae.model_copy(update={"threads": 1})})


def main(argv: Sequence[str] | None = None) -> None:
    args = parse(bench_parser(__doc__), argv, "depth_visibility")
    params = load_params(args.params)
    if not args.smoke:
        figures = visibility(params, VAE_FRAMES)
    else:
        with tempfile.TemporaryDirectory(prefix="bench_depth_visibility-") as tmp:
            params = smoke_profile(params, Path(tmp))
            figures = visibility(params, SMOKE_VAE_FRAMES)
    write_results(figures, args, params, ("sim", "ingest", "vae"),
                  threads=(params.vae.threads,))


if __name__ == "__main__":
    main()
