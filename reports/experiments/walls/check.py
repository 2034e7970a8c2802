"""Do the robot and the person stay inside the room in a long run? The walls' figures of
every session of a profile, from the physics alone (nothing recorded, no replays).

Why: the default profile's 48 sessions are a small sample of the guard's situations
(docs/simulator.md, "Walls"); this integrates ``--sessions`` sessions per participant
exactly as ``simulate`` does (:func:`hapticguide.sim.simulate.session_physics`), each
checked by :func:`~hapticguide.sim.simulate.session_walls` (which fails on a body in a
wall), and writes the pooled figures: the minimum clearance of each body over every
physics step, the share of ticks within 0.3 m and 0.1 m of a wall, the person's contacts
and the robot's escape-turn time.

Run from the repository root::

    .venv/bin/python reports/experiments/walls/check.py --sessions 48
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from hapticguide.config import load_params
from hapticguide.io import atomic_write_json
from hapticguide.sim.calibration import wall_figures
from hapticguide.sim.simulate import session_name, session_physics, session_walls

OUT = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--sessions", type=int, default=48, help="sessions per participant")
    ap.add_argument("--out", type=Path, default=OUT / "results.json")
    args = ap.parse_args()
    params = load_params(args.params)
    start = time.perf_counter()
    walls = []
    for participant in params.sim.participants:
        for index in range(args.sessions):
            phys = session_physics(params, participant, index)
            walls.append(session_walls(params, phys.person, phys.truth,
                                       f"{participant}/{session_name(index)}"))
    figures = wall_figures(walls)
    atomic_write_json({"sessions_per_participant": args.sessions, "sessions": len(walls),
                       "room_m": params.sim.room_m, "figures": figures,
                       "wall_s": round(time.perf_counter() - start, 1)}, args.out)
    print(figures)


if __name__ == "__main__":
    main()
