"""Does the simulator look like the paper's data? Model-free figures, no trained model.

Per participant, on 4 Hz samples of the truth: mean walking speed, lateral sway
peak-to-peak, torso yaw oscillation, and the paper's delayed-robot baseline (``n`` fitted on
that participant's sessions, evaluated on 20-tick windows: 8 observed, 12 predicted). From
the simulator itself: the intrinsic spread of the future (the same robot path and past,
other person noise; :func:`hapticguide.sim.simulate.intrinsic_spread`, read from the
simulator's truth file: :mod:`hapticguide.sim.truth`). From the pipeline's
ridge references: linear probes of what H and D carry beyond R and P
(:func:`calibration_markdown`, rendered by the report stage).

The targets come from the paper's Table I (baseline within ``TOLERANCE``), gait figures of
slow guided walking (sway 4-8 cm, 0.3-0.6 m/s) and, for the spread, the paper's own best
FDE (0.057 m, which bounds the irreducible part from above) and a floor that keeps the
future from being a deterministic function of the robot's path.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.data.predictions import ridge_method
from hapticguide.evaluation.baselines import delayed_robot_predict, fit_delay
from hapticguide.evaluation.metrics import summarize
from hapticguide.geometry import relative_pose, wrap_angle
from hapticguide.io import atomic_write_json
from hapticguide.sim.truth import SessionTruth, TickSamples, Walls, read_truth

PAPER_BASELINE = {"MDE": 0.0813, "FDE": 0.0963, "MAE": 7.543, "FAE": 8.978}
TOLERANCE = 0.35
TARGETS = {"best_n": (6, 10), "sway_pp_m": (0.04, 0.08), "speed_m_s": (0.3, 0.6),
           "intrinsic_spread_m": (0.02, 0.06)}
RANGE_TARGETS = ("best_n", "sway_pp_m", "speed_m_s", "intrinsic_spread_m")
#: clearances (body edge to wall, m) whose share of ticks the walls table reports
NEAR_WALL_M = (0.3, 0.1)
BODIES = ("robot", "person")


def _windows(a: np.ndarray, length: int) -> np.ndarray:
    return np.lib.stride_tricks.sliding_window_view(a, length, axis=0).transpose(0, 2, 1)


def baseline_windows(
    samples: list[TickSamples], n: int, obs: int, pred: int
) -> tuple[np.ndarray, np.ndarray]:
    """Delayed-robot predictions and truths for all stride-1 windows with robot history n."""
    preds, trues = [], []
    for s in samples:
        start = max(0, n - (obs - 1))  # first window whose robot(t0 - n) exists
        if len(s.robot) - start < obs + pred:
            continue
        h = _windows(s.torso[start:], obs + pred)
        r = _windows(s.robot[start - n + obs - 1 : len(s.robot) - n], pred + 1)
        k = min(len(h), len(r))
        preds.append(delayed_robot_predict(r[:k], h[:k, obs - 1], n))
        trues.append(h[:k, obs:])
    if not preds:
        return np.zeros((0, pred, 3)), np.zeros((0, pred, 3))
    return np.concatenate(preds), np.concatenate(trues)


def gait_figures(samples: list[TickSamples], tick_hz: float) -> dict[str, float]:
    """Mean walking speed, lateral sway peak-to-peak and torso yaw oscillation amplitude."""
    speeds, sway, yaw = [], [], []
    for s in samples:
        step = np.hypot(*np.diff(s.walk[:, :2], axis=0).T) * tick_hz
        moving = step > 0.15
        speeds.append(step[moving])
        lateral = relative_pose(s.walk, s.torso)[:, 1]
        dyaw = np.degrees(wrap_angle(s.torso[:, 2] - s.walk[:, 2]))
        # peak-to-peak over ~one stride (2 s) windows while walking, then the median
        w = round(2 * tick_hz)
        for i in range(0, len(lateral) - w, w):
            if moving[i : i + w].all():
                sway.append(np.ptp(lateral[i : i + w]))
                yaw.append(np.ptp(dyaw[i : i + w]) / 2)
    return {
        "speed_m_s": float(np.concatenate(speeds).mean()),
        "sway_pp_m": float(np.median(sway)) if sway else float("nan"),
        "yaw_osc_deg": float(np.median(yaw)) if yaw else float("nan"),
    }


def calibrate(
    samples: list[TickSamples], tick_hz: float, obs: int, pred: int, max_delay: int
) -> dict[str, object]:
    """All calibration figures for one group of sessions (one participant or everyone)."""
    n, curve = fit_delay([s.robot for s in samples], [s.torso for s in samples], max_delay)
    p, t = baseline_windows(samples, n, obs, pred)
    return {
        "sessions": len(samples),
        "windows": len(p),
        "best_n": n,
        "delay_distance_m": {str(k): round(v, 4) for k, v in curve.items()},
        "baseline": summarize(p, t) if len(p) else None,
        **gait_figures(samples, tick_hz),
    }


def check_targets(fig: dict[str, object]) -> dict[str, bool]:
    """Which calibration targets one group of sessions meets."""
    ok = {k: TARGETS[k][0] <= fig[k] <= TARGETS[k][1] for k in RANGE_TARGETS}
    base = fig["baseline"] or {}
    for k, paper in PAPER_BASELINE.items():
        ok[k] = k in base and abs(base[k] - paper) <= TOLERANCE * paper
    return ok


def _spread(sessions: Sequence[SessionTruth]) -> dict[str, float | int]:
    values = np.concatenate([s.branches.spread_m for s in sessions])
    minutes = sum(s.duration_s for s in sessions) / 60
    return {"intrinsic_spread_m": float(np.sqrt(np.mean(values**2))),
            "spread_branches": int(values.size),
            "hesitations_per_min": float(sum(s.hesitations for s in sessions) / minutes)}


def wall_figures(walls: Sequence[Walls]) -> dict:
    """How near the walls a group of sessions came (their :class:`Walls`): per body, the
    share of ticks with its clearance under each of :data:`NEAR_WALL_M`, and its minimum
    clearance (physics rate); the person's wall contacts; the seconds the robot turned on
    the wall guard."""
    out: dict = {"ticks": int(sum(w.robot_clearance.size for w in walls))}
    for body in BODIES:
        c = np.concatenate([getattr(w, f"{body}_clearance") for w in walls])
        out[body] = {**{f"within_{d:g}_m": float(np.mean(c < d)) for d in NEAR_WALL_M},
                     "min_clearance_m": float(min(getattr(w, f"{body}_min_m") for w in walls))}
    out["person"]["wall_contacts"] = int(sum(w.contacts for w in walls))
    out["robot"]["guard_s"] = float(sum(w.guard_s for w in walls))
    return out


def calibration_report(params: Params, sessions: Sequence[SessionTruth],
                       meta: Mapping[str, str]) -> dict:
    """Calibration figures per participant and overall, with the targets they are held to.

    ``meta``: how the truth file was made (:func:`hapticguide.sim.truth.write_truth`)."""
    args = (float(meta["tick_hz"]), params.windows.obs_steps, params.windows.pred_steps,
            params.calibration.max_delay_steps)
    participants = list(dict.fromkeys(s.participant for s in sessions))
    per = {}
    for p in participants:
        group = [s for s in sessions if s.participant == p]
        fig = {**calibrate([s.ticks for s in group], *args), **_spread(group)}
        per[p] = {**fig, "meets": check_targets(fig)}
    overall = {**calibrate([s.ticks for s in sessions], *args), **_spread(sessions)}
    overall["meets"] = check_targets(overall)
    return {
        "paper_baseline": PAPER_BASELINE,
        "tolerance": TOLERANCE,
        "targets": {k: list(v) for k, v in TARGETS.items()},
        "spread": {"horizon_s": float(meta["spread_horizon_s"]),
                   "points_per_session": int(meta["spread_points"]),
                   "replicas": int(meta["spread_replicas"])},
        "profile": {
            "participants": len(participants),
            "sessions": len(sessions),
            "recorded_s": round(sum(s.duration_s for s in sessions), 1),
            "disk_bytes": sum(s.bytes for s in sessions),
            "depth_camera": meta["depth_camera"],
        },
        "overall": overall,
        "participants": per,
        "walls": {"room_m": params.sim.room_m,
                  "overall": wall_figures([s.walls for s in sessions]),
                  "sessions": {f"{s.participant}/{s.session}": wall_figures([s.walls])
                               for s in sessions}},
    }


def run_calibration(params: Params) -> dict:
    """The ``calibrate`` stage: the figures of the simulator's truth file, written to
    ``calibration.report_json`` (the report stage renders them with the probes)."""
    sessions, meta = read_truth(params.calibration.truth_file)
    if not sessions:
        raise ValueError(f"{params.calibration.truth_file}: no sessions")
    report = calibration_report(params, sessions, meta)
    atomic_write_json(report, params.calibration.report_json)
    return report


def probe_variants() -> dict[str, str]:
    """Linear probes: the ridge of each variant but R (registry order) against the ridge of
    R (R + observed P); variant name -> what it adds (``+ H + D``)."""
    return {v.name: " ".join(f"+ {m.letter}" for m in v.modalities)
            for v in registry.variants() if v.modalities}


def _probe_lines(probes: dict[str, dict[str, dict]]) -> list[str]:
    inputs = f"{registry.BASE} + {registry.PERSON}"  # the ridge of R: R, the observed P
    lines = [
        "## Linear probes: information per modality",
        "",
        "A ridge regression on the observed inputs of each variant (fitted on the training",
        "sessions of each fold, penalty chosen on its validation sessions, scored on the test",
        f"sessions), compared with the ridge of {inputs} on the same windows. Negative ΔMDE: "
        "the",
        "modality carries information a linear model can use. 95 % CI: session-cluster",
        "bootstrap; p: session-level sign-flip test. This shows whether the information is",
        "there; whether the GRU uses it is the experiment (`reports/ablation.md`).",
        "",
        "| protocol | probe | ΔMDE [m] | 95 % CI [m] | p | verdict | sessions |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    base = ridge_method(registry.BASE)
    rows = [(protocol, name, probes[protocol][f"{ridge_method(v)}_vs_{base}"])
            for protocol in sorted(probes) for v, name in probe_variants().items()
            if f"{ridge_method(v)}_vs_{base}" in probes[protocol]]
    for protocol, name, c in rows:
        lines.append(
            f"| {protocol} | {inputs} {name} | {c['window_dMDE_m']:+.4f} | "
            f"[{c['ci95_low']:+.4f}, {c['ci95_high']:+.4f}] | {c['p_sign_flip']:.4f} | "
            f"{c['verdict']} | {c['sessions']} |")
    if not rows:
        lines.append("| — | no ridge predictions of the variants | | | | | |")
    return lines


def calibration_markdown(report: dict, probes: dict[str, dict[str, dict]]) -> str:
    """``reports/sim_calibration.md``: the simulate stage's figures and the linear probes
    (the ablation comparisons ``ridge_<v>_vs_ridge_R`` per protocol)."""
    rows = [("all", report["overall"]), *list(report["participants"].items())]
    pb = PAPER_BASELINE
    sp = report["spread"]
    lines = [
        "# Simulator calibration",
        "",
        "Model-free yardsticks of the simulated recordings. The paper's delayed-robot baseline",
        "and gait figures on 4 Hz samples of the simulated poses (20-tick windows, 8 observed,",
        f"12 predicted). Targets: baseline within ±{report['tolerance']:.0%} of the paper "
        f"(MDE {pb['MDE']} m, FDE {pb['FDE']} m, MAE {pb['MAE']}°, FAE {pb['FAE']}°), best n "
        f"in {TARGETS['best_n']}, sway {TARGETS['sway_pp_m']} m, speed {TARGETS['speed_m_s']} "
        f"m/s, intrinsic spread {TARGETS['intrinsic_spread_m']} m.",
        "",
        f"*Intrinsic spread*: at {sp['points_per_session']} "
        f"tick{'s' if sp['points_per_session'] > 1 else ''} of every session the",
        f"person is replayed {sp['replicas'] - 1} times with the same robot path and the same",
        "past but other person noise after the tick (pace and turn preferences, hesitations,",
        f"steps); the RMS distance of the torso from the replicas' mean {sp['horizon_s']:g} s",
        "later is what no predictor can remove (the paper's best FDE, 0.057 m, bounds it from",
        "above). The replicas' futures are also the truth the predicted Gaussians are scored",
        "against (`uncertainty.md`, \"Against the simulator's truth\").",
        "A `*` marks a figure outside its target.",
        "",
        "| group | sessions | windows | n | MDE [m] | FDE [m] | MAE [°] | FAE [°] "
        "| sway p-p [m] | yaw osc [°] | speed [m/s] | spread [m] | hesitations / min |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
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
            f"| {cell('speed_m_s', f['speed_m_s'], '.2f')} "
            f"| {cell('intrinsic_spread_m', f['intrinsic_spread_m'], '.3f')} "
            f"| {f['hesitations_per_min']:.1f} |"
        )
    return "\n".join([*lines, "", *_wall_lines(report["walls"]), "",
                      *_probe_lines(probes)]) + "\n"


def _wall_lines(walls: dict) -> list[str]:
    """The walls table: one row for all sessions, then one per session."""
    near = " | ".join(f"< {d:g} m" for d in NEAR_WALL_M)
    lines = [
        "## Walls",
        "",
        f"How near the walls of the {walls['room_m']:g} m room the bodies came: the share of "
        "ticks whose",
        "clearance (the robot's footprint or the person's body, edge to wall) is under "
        f"{' and '.join(f'{d:g} m' for d in NEAR_WALL_M)},",
        "the minimum clearance at the physics rate (never negative: the simulator refuses a "
        "body in a",
        "wall), the person's wall contacts (they bump and stop) and the seconds the robot "
        "spent on the",
        "wall guard's escape turns (docs/simulator.md, \"Walls\").",
        "",
        f"| session | ticks | robot {near} | robot min [m] | guard [s] | person {near} "
        "| person min [m] | contacts |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, w in [("all", walls["overall"]), *walls["sessions"].items()]:
        r, p = w["robot"], w["person"]
        shares = {b: " | ".join(f"{100 * w[b][f'within_{d:g}_m']:.1f} %" for d in NEAR_WALL_M)
                  for b in BODIES}
        lines.append(f"| {name} | {w['ticks']} | {shares['robot']} | "
                     f"{r['min_clearance_m']:.3f} | {r['guard_s']:.1f} | {shares['person']} | "
                     f"{p['min_clearance_m']:.3f} | {p['wall_contacts']} |")
    return lines
