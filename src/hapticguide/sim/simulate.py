"""The ``simulate`` stage: generate every session of the profile and its ground truth.

The truth (``calibration.truth_file``: :mod:`hapticguide.sim.truth`) is what the
``calibrate`` stage computes the simulator's model-free figures from.

Sessions are independent and seeded by (seed, participant, session), so they run in worker
processes in any order and still give identical files.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hapticguide.config import Params
from hapticguide.io import remove_stale
from hapticguide.sim.intent import PersonNoise
from hapticguide.sim.participants import (
    Participant,
    draw_participant,
    seed_sequence,
    session_traits,
)
from hapticguide.sim.physics import Truth, body_radius, physics_steps, simulate_truth
from hapticguide.sim.recorder import SessionRecorder, session_start_ns
from hapticguide.sim.room import clearance
from hapticguide.sim.truth import Branches, SessionTruth, TickSamples, Walls, write_truth


@dataclass(kw_only=True)
class SessionResult(SessionTruth):
    """What one generated session reports back to the parent process: its truth, and the
    file written."""

    path: str
    messages: dict[str, int]  # messages per topic


def session_name(index: int) -> str:
    return f"s{index + 1:03d}"


def session_person(params: Params, person: Participant, index: int) -> Participant:
    """``person`` (as drawn by :func:`draw_participant`) on the day of session ``index``."""
    sim = params.sim
    rng = np.random.default_rng(seed_sequence(sim.seed, person.id, 3, index))
    return session_traits(person, sim.population.session_variation, rng)


def session_robot_rng(params: Params, participant: str,
                      index: int) -> tuple[np.random.Generator, float]:
    """The robot's generator of one session after drawing the session length from it."""
    rng = np.random.default_rng(seed_sequence(params.sim.seed, participant, 1, index))
    return rng, float(rng.uniform(*params.sim.duration_s))


def tick_indices(truth: Truth, tick_hz: float) -> np.ndarray:
    """Physics rows of the tick instants (every 1 / ``tick_hz`` s from t = 0), the grid
    ``sync`` resamples the recording on."""
    return np.searchsorted(truth.t, np.arange(0, truth.t[-1] + 1e-9, 1.0 / tick_hz))


def branch_futures(params: Params, participant: str, index: int, person: Participant,
                   noise: PersonNoise, truth: Truth) -> Branches:
    """The person's futures after ``spread_points`` tick instants of the session.

    At each instant (a tick, spread evenly over the session) the session is replayed
    ``spread_replicas - 1`` times with the same robot path and the same person noise up
    to and including the tick, fresh person noise after it. The futures (the recorded one
    first) at the ``spread_horizon_s * tick_hz`` ticks after the instant are samples of
    the person's true conditional future: no sensor and no model is involved, so their
    spread bounds what any predictor can reach, and a predicted distribution can be
    checked against them.
    """
    cal, sim = params.calibration, params.sim
    tick_hz = params.ingest.tick_hz
    horizon = round(cal.spread_horizon_s * tick_hz)
    last = int(truth.t[-1] * tick_hz + 1e-9)  # the session's last tick
    ticks = [round((last - horizon) * (b + 1) / (cal.spread_points + 1))
             for b in range(cal.spread_points)]
    futures = np.zeros((len(ticks), cal.spread_replicas, horizon, 3))
    grid = tick_indices(truth, tick_hz)
    for b, k in enumerate(ticks):
        i_fork = int(grid[k]) + 1
        rows = grid[k + 1:k + 1 + horizon]
        futures[b, 0] = truth.torso[rows]
        for r in range(1, cal.spread_replicas):
            rng, _ = session_robot_rng(params, participant, index)
            fork = noise.branch(i_fork, np.random.default_rng(
                seed_sequence(sim.seed, participant, 4, index, b, r)))
            replica = simulate_truth(sim, person, float(truth.t[rows[-1]]), rng, fork)
            futures[b, r] = replica.torso[tick_indices(replica, tick_hz)[k + 1:k + 1 + horizon]]
    return Branches(ticks, futures)


#: how far past a wall a body's edge may be before simulate refuses it: float rounding
WALL_TOLERANCE_M = 1e-9


def session_walls(params: Params, person: Participant, truth: Truth, label: str) -> Walls:
    """The session's :class:`Walls`, after checking that neither body is in a wall at any
    physics step: the simulator never writes a recording that could not happen. Raises
    ``ValueError`` naming ``label`` (participant/session), the body and the time."""
    sim = params.sim
    bodies = {"robot's footprint": clearance(truth.robot[:, :2], sim.robot.footprint_radius_m,
                                            sim.room_m),
              "person's body": clearance(truth.walk[:, :2], body_radius(person), sim.room_m)}
    for body, c in bodies.items():
        if c.min() < -WALL_TOLERANCE_M:
            i = int(c.argmin())
            raise ValueError(f"{label}: the {body} is {-c[i]:.3f} m into a wall at "
                             f"t = {truth.t[i]:.3f} s")
    # a body held at a wall sits at it to the rounding of room_m - radius
    robot, person_c = (np.maximum(c, 0.0) for c in bodies.values())
    idx = tick_indices(truth, params.ingest.tick_hz)
    contacts = int(truth.wall_contact[0] + np.sum(truth.wall_contact[1:]
                                                  & ~truth.wall_contact[:-1]))
    return Walls(robot[idx], person_c[idx], float(robot.min()), float(person_c.min()),
                 contacts, float(truth.guarded.sum() / sim.physics_hz))


@dataclass
class SessionPhysics:
    """One session's draws and physics, seeded by (seed, participant, session): the
    participant and their day, the session length, the person's noise, the truth, and the
    robot's generator where the physics left it (the recorder's sensors draw from it)."""

    base: Participant
    person: Participant
    duration_s: float
    noise: PersonNoise
    truth: Truth
    rng: np.random.Generator


def session_physics(params: Params, participant: str, index: int) -> SessionPhysics:
    """Integrate session ``index`` of ``participant`` as ``simulate`` does."""
    sim = params.sim
    base = draw_participant(participant, sim.population, sim.seed)
    person = session_person(params, base, index)
    rng, duration = session_robot_rng(params, participant, index)
    noise = PersonNoise.draw(np.random.default_rng(seed_sequence(sim.seed, participant, 2, index)),
                             physics_steps(sim, duration))
    return SessionPhysics(base, person, duration, noise,
                          simulate_truth(sim, person, duration, rng, noise), rng)


def simulate_session(params: Params, participant: str, index: int, order: int) -> SessionResult:
    """Simulate and record session ``index`` of ``participant`` (``order``: global position)."""
    sim = params.sim
    phys = session_physics(params, participant, index)
    base, person, duration, noise, truth, rng = (phys.base, phys.person, phys.duration_s,
                                                 phys.noise, phys.truth, phys.rng)
    walls = session_walls(params, person, truth, f"{participant}/{session_name(index)}")
    out = Path(sim.out_dir) / participant / f"{session_name(index)}.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "session": {"participant": participant, "session": session_name(index),
                    "source": "sim", "seed": str(sim.seed)},
        "participant_traits": {k: str(v) for k, v in base.as_dict().items()},
        "session_traits": {k: str(v) for k, v in person.as_dict().items()},
    }
    counts = SessionRecorder(sim, person, truth, rng, session_start_ns(sim, order)).write(out, meta)
    idx = tick_indices(truth, params.ingest.tick_hz)
    ticks = TickSamples(truth.robot[idx], truth.torso[idx], truth.walk[idx])
    branches = branch_futures(params, participant, index, person, noise, truth)
    hesitations = int(np.sum(truth.hesitating[1:] & ~truth.hesitating[:-1]))
    return SessionResult(participant=participant, session=session_name(index),
                         duration_s=duration, start_ns=session_start_ns(sim, order),
                         bytes=out.stat().st_size, hesitations=hesitations,
                         branches=branches, ticks=ticks, walls=walls, path=str(out),
                         messages=counts)


def _clean(out_dir: Path, participants: list[str]) -> None:
    """Remove session files of an earlier run so the folder holds exactly this profile."""
    remove_stale(out_dir, ["*/*.mcap", "*/*.mcap.tmp"])
    for d in out_dir.glob("*"):
        if d.is_dir() and d.name not in participants and not any(d.iterdir()):
            d.rmdir()


def run_simulation(params: Params, progress: bool = True) -> list[SessionResult]:
    """Generate all sessions (in parallel workers) and write their truth file."""
    sim = params.sim
    out_dir = Path(sim.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _clean(out_dir, sim.participants)
    jobs = [(p, i) for p in sim.participants for i in range(sim.sessions_per_participant)]
    results: list[SessionResult] = []
    bar = tqdm(total=len(jobs), desc="simulate", unit="session", disable=not progress)
    if sim.workers == 1:
        for order, (p, i) in enumerate(jobs):
            results.append(simulate_session(params, p, i, order))
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=sim.workers) as pool:
            futures = [pool.submit(simulate_session, params, p, i, order)
                       for order, (p, i) in enumerate(jobs)]
            for fut, (p, i) in zip(futures, jobs, strict=True):
                try:
                    results.append(fut.result())
                except Exception as err:
                    raise RuntimeError(f"simulating {p}/{session_name(i)} failed: {err}") from err
                bar.update()
    bar.close()
    cal = params.calibration
    write_truth(results, cal.truth_file, {
        "tick_hz": params.ingest.tick_hz, "spread_horizon_s": cal.spread_horizon_s,
        "spread_points": cal.spread_points, "spread_replicas": cal.spread_replicas,
        "spread_ticks": round(cal.spread_horizon_s * params.ingest.tick_hz),
        "depth_camera": sim.sensors.depth_camera})
    return results
