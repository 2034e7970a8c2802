"""The ``simulate`` stage: generate every session of the profile and its calibration report.

Sessions are independent and seeded by (seed, participant, session), so they run in worker
processes in any order and still give identical files.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hapticguide.config import Params
from hapticguide.sim.calibration import (
    PAPER_BASELINE,
    TARGETS,
    TOLERANCE,
    TickSamples,
    calibrate,
    check_targets,
)
from hapticguide.sim.participants import draw_participant, seed_sequence
from hapticguide.sim.physics import simulate_truth
from hapticguide.sim.recorder import SessionRecorder, session_start_ns


@dataclass
class SessionResult:
    """What one generated session reports back to the parent process."""

    participant: str
    session: str
    path: str
    duration_s: float
    bytes: int
    messages: dict[str, int]
    ticks: TickSamples


def session_name(index: int) -> str:
    return f"s{index + 1:03d}"


def simulate_session(params: Params, participant: str, index: int, order: int) -> SessionResult:
    """Simulate and record session ``index`` of ``participant`` (``order``: global position)."""
    sim = params.sim
    person = draw_participant(participant, sim.population, sim.seed)
    rng = np.random.default_rng(seed_sequence(sim.seed, participant, 1, index))
    duration = float(rng.uniform(*sim.duration_s))
    truth = simulate_truth(sim, person, duration, rng)
    out = Path(sim.out_dir) / participant / f"{session_name(index)}.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "session": {"participant": participant, "session": session_name(index),
                    "source": "sim", "seed": str(sim.seed)},
        "participant_traits": {k: str(v) for k, v in person.as_dict().items()},
    }
    counts = SessionRecorder(sim, person, truth, rng, session_start_ns(sim, order)).write(out, meta)
    step = 1.0 / params.ingest.tick_hz
    idx = np.searchsorted(truth.t, np.arange(0, truth.t[-1] + 1e-9, step))
    ticks = TickSamples(truth.robot[idx], truth.torso[idx], truth.walk[idx])
    return SessionResult(participant, session_name(index), str(out), duration,
                         out.stat().st_size, counts, ticks)


def _clean(out_dir: Path, participants: list[str]) -> None:
    """Remove session files of an earlier run so the folder holds exactly this profile."""
    for f in sorted(out_dir.glob("*/*.mcap")) + sorted(out_dir.glob("*/*.mcap.tmp")):
        f.unlink()
    for d in out_dir.glob("*"):
        if d.is_dir() and d.name not in participants and not any(d.iterdir()):
            d.rmdir()


def run_simulation(params: Params, progress: bool = True) -> list[SessionResult]:
    """Generate all sessions (in parallel workers) and write the calibration reports."""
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
    write_calibration(params, results)
    return results


def calibration_report(params: Params, results: list[SessionResult]) -> dict:
    """Calibration figures per participant and overall, with the targets they are held to."""
    args = (params.ingest.tick_hz, params.windows.obs_steps, params.windows.pred_steps,
            params.calibration.max_delay_steps)
    groups = {p: [r.ticks for r in results if r.participant == p] for p in params.sim.participants}
    per = {}
    for p, ticks in groups.items():
        fig = calibrate(ticks, *args)
        per[p] = {**fig, "meets": check_targets(fig)}
    overall = calibrate([r.ticks for r in results], *args)
    overall["meets"] = check_targets(overall)
    return {
        "paper_baseline": PAPER_BASELINE,
        "tolerance": TOLERANCE,
        "targets": {k: list(v) for k, v in TARGETS.items()},
        "profile": {
            "participants": len(params.sim.participants),
            "sessions": len(results),
            "recorded_s": round(sum(r.duration_s for r in results), 1),
            "disk_bytes": sum(r.bytes for r in results),
        },
        "overall": overall,
        "participants": per,
    }


def _md(report: dict) -> str:
    rows = [("all", report["overall"]), *list(report["participants"].items())]
    lines = [
        "# Simulator calibration",
        "",
        "The paper's delayed-robot baseline and gait figures on 4 Hz samples of the simulated",
        f"poses (20-tick windows, 8 observed, 12 predicted). Targets: baseline within "
        f"±{report['tolerance']:.0%} of the paper "
        f"(MDE {PAPER_BASELINE['MDE']} m, FDE {PAPER_BASELINE['FDE']} m, "
        f"MAE {PAPER_BASELINE['MAE']}°, FAE {PAPER_BASELINE['FAE']}°), best n in "
        f"{TARGETS['best_n']}, sway {TARGETS['sway_pp_m']} m, speed {TARGETS['speed_m_s']} m/s.",
        "A `*` marks a figure outside its target.",
        "",
        "| group | sessions | windows | n | MDE [m] | FDE [m] | MAE [°] | FAE [°] "
        "| sway p-p [m] | yaw osc [°] | speed [m/s] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, f in rows:
        ok, b = f["meets"], f["baseline"] or {}

        def cell(key: str, value: float, fmt: str, ok: dict = ok) -> str:
            return f"{value:{fmt}}" + ("" if ok.get(key, True) else " *")

        lines.append(
            f"| {name} | {f['sessions']} | {f['windows']} | {cell('best_n', f['best_n'], 'd')} | "
            + " | ".join(cell(k, b.get(k, float("nan")), ".4f" if k.endswith("DE") else ".2f")
                         for k in ("MDE", "FDE", "MAE", "FAE"))
            + f" | {cell('sway_pp_m', f['sway_pp_m'], '.3f')} | {f['yaw_osc_deg']:.2f} "
            f"| {cell('speed_m_s', f['speed_m_s'], '.2f')} |"
        )
    return "\n".join(lines) + "\n"


def write_calibration(params: Params, results: list[SessionResult]) -> dict:
    report = calibration_report(params, results)
    js, md = Path(params.calibration.report_json), Path(params.calibration.report_md)
    js.parent.mkdir(parents=True, exist_ok=True)
    js.write_text(json.dumps(report, indent=2) + "\n")
    md.write_text(_md(report))
    return report
