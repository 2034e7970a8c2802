"""The room's walls: the simulated robot and person stay inside, a camera outside the room
is refused, and the calibration page reports how near the walls every session came."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from hapticguide.config import Params, ParamsError, parse_params
from hapticguide.sim import physics, room
from hapticguide.sim import simulate as sim_stage
from hapticguide.sim.calibration import calibration_markdown
from hapticguide.sim.depth import BodyShape, CameraModel, CameraOutsideRoomError, DepthCamera
from hapticguide.sim.intent import PersonNoise
from hapticguide.sim.participants import Participant, draw_participant, seed_sequence
from hapticguide.sim.recorder import SessionRecorder

PARAMS_YAML = Path(__file__).parents[1] / "params.yaml"


def cornered(params: Params) -> Params:
    """A small room, sharp waypoint turns and the fastest cruise: a guide that, without
    its wall rule, drives into walls in most sessions."""
    sim = params.sim
    robot = sim.robot.model_copy(update={"waypoint_turn_std_deg": 90.0,
                                         "speed_m_s": (0.4, 0.45)})
    return params.model_copy(update={"sim": sim.model_copy(update={
        "room_m": 4.0, "physics_hz": 100.0, "robot": robot})})


def walls_of(params: Params, sessions: int = 12, duration: float = 30.0
             ) -> list[tuple[physics.Truth, Participant]]:
    """Truth of ``sessions`` sessions, each with its person."""
    sim = params.sim
    out = []
    for k in range(sessions):
        participant = sim.participants[k % len(sim.participants)]
        person = draw_participant(participant, sim.population, sim.seed)
        rng = np.random.default_rng(seed_sequence(sim.seed, participant, 1, k))
        noise = PersonNoise.draw(np.random.default_rng(seed_sequence(sim.seed, participant, 2, k)),
                                 physics.physics_steps(sim, duration))
        out.append((physics.simulate_truth(sim, person, duration, rng, noise), person))
    return out


def min_clearances(params: Params, runs) -> tuple[float, float]:
    sim = params.sim
    return (min(room.clearance(t.robot[:, :2], sim.robot.footprint_radius_m, sim.room_m).min()
                for t, _ in runs),
            min(room.clearance(t.walk[:, :2], physics.body_radius(p), sim.room_m).min()
                for t, p in runs))


def test_a_cornered_guide_and_its_person_stay_inside_the_room(real_params: Params) -> None:
    params = cornered(real_params)
    runs = walls_of(params)
    robot, person = min_clearances(params, runs)
    assert robot >= 0 and person >= 0
    guarded = [t.guarded.mean() for t, _ in runs]
    assert sum(g > 0 for g in guarded) >= len(runs) // 2, "the scenario must test the guard"


def test_every_waypoint_lies_inside_the_margins(real_params: Params) -> None:
    """Also the fallback of a guide boxed into a corner (cornered: 50 failed draws happen)."""
    params = cornered(real_params)
    sim = params.sim
    lo, hi = sim.robot.wall_margin_m, sim.room_m - sim.robot.wall_margin_m
    for seed in range(20):
        wps = physics._Waypoints(np.random.default_rng(seed), sim, (2.0, 2.0), 0.75)
        points = np.array([wps.get(i) for i in range(40)])
        assert points.min() >= lo and points.max() <= hi


def test_without_the_guard_the_cornered_guide_drives_into_a_wall(
        real_params: Params, monkeypatch: pytest.MonkeyPatch) -> None:
    """What the test above would see if the guard did nothing: it can fail."""
    monkeypatch.setattr(room.WallGuard, "check", lambda self, *a: None)
    params = cornered(real_params)
    robot, _ = min_clearances(params, walls_of(params))
    assert robot < -0.1


def test_walls_stop_the_person_as_a_body(real_params: Params,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """A wide body (0.93 m radius, not a round number: held at the far walls its edge is
    there to the rounding) meets the walls often: it is held at them, never through, and
    simulate accepts the session."""
    monkeypatch.setattr(physics, "BODY_RADIUS_M", 0.93)
    runs = walls_of(real_params, sessions=4)
    _, person = min_clearances(real_params, runs)
    assert person >= -sim_stage.WALL_TOLERANCE_M
    contacts = [(t, p) for t, p in runs if t.wall_contact.any()]
    assert contacts, "the scenario must make the person touch a wall"
    for t, p in contacts:
        held = room.clearance(t.walk[t.wall_contact, :2], physics.body_radius(p),
                              real_params.sim.room_m)
        assert held.max() < 1e-3  # at the wall (the arm may have pulled it off since)
        walls = sim_stage.session_walls(real_params, p, t, "p0x/s00x")
        assert walls.contacts > 0 and walls.person_min_m == 0.0


def test_a_body_in_a_wall_is_refused_naming_the_session_and_time(
        real_params: Params, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(room.WallGuard, "check", lambda self, *a: None)
    params = cornered(real_params)
    for k, (truth, person) in enumerate(walls_of(params, sessions=4)):
        c = room.clearance(truth.robot[:, :2], params.sim.robot.footprint_radius_m, 4.0)
        if c.min() < 0:
            with pytest.raises(ValueError, match=r"p0\d/s00\d: the robot's footprint is "
                                                 r"\d\.\d{3} m into a wall at t = \d+\.\d{3} s"):
                sim_stage.session_walls(params, person, truth, f"p0{k + 1}/s00{k + 1}")
            return
    pytest.fail("no session of the unguarded scenario left the room")


def test_the_renderer_refuses_a_camera_outside_the_room() -> None:
    camera = DepthCamera(CameraModel(), 6.0)
    shape = BodyShape()
    rng = np.random.default_rng(0)
    assert camera.render((3.0, 3.0, 0.0), None, shape, rng).any()
    for pose in [(6.2, 3.0, 0.0), (-0.5, 3.0, math.pi), (3.0, 7.0, 0.0)]:
        with pytest.raises(CameraOutsideRoomError, match=r"outside the 6 m room"):
            camera.render(pose, None, shape, rng)
    # the camera sits 0.1 m ahead of the robot's centre: a centre inside is not enough
    with pytest.raises(CameraOutsideRoomError, match=r"\(6\.050, 3\.000, 1\.300\)"):
        camera.render((5.95, 3.0, 0.0), None, shape, rng)


def test_the_recorder_names_the_file_and_time_of_a_frame_outside(
        real_params: Params, tmp_path: Path) -> None:
    sim = real_params.sim
    truth, _ = walls_of(real_params, sessions=1, duration=5.0)[0]
    truth.robot[700:, 0] += 10.0  # from t = 3.5 s the robot is east of the room
    person = draw_participant("p01", sim.population, sim.seed)
    out = tmp_path / "p01" / "s001.mcap"
    recorder = SessionRecorder(sim, person, truth, np.random.default_rng(0), sim.start_time_ns)
    with pytest.raises(CameraOutsideRoomError,
                       match=r"s001\.mcap: depth frame at t = 3\.\d{3} s: the depth camera at "):
        recorder.write(out, {})
    assert not out.exists() and not list(tmp_path.rglob("*.tmp"))


def test_the_calibration_page_reports_the_walls(tiny_run) -> None:
    params, results = tiny_run
    report = json.loads(Path(params.calibration.report_json).read_text())
    walls = report["walls"]
    assert set(walls["sessions"]) == {f"{r.participant}/{r.session}" for r in results}
    for w in [walls["overall"], *walls["sessions"].values()]:
        for body in ("robot", "person"):
            b = w[body]
            assert b["min_clearance_m"] >= 0
            assert 0 <= b["within_0.1_m"] <= b["within_0.3_m"] <= 1
    assert walls["overall"]["ticks"] == sum(w["ticks"] for w in walls["sessions"].values())
    page = calibration_markdown(report, {})
    assert "## Walls" in page
    for r in results:
        assert f"\n| {r.participant}/{r.session} | " in page


@pytest.mark.parametrize(("key", "value", "needle"), [
    ("footprint_radius_m", 0.2, "must cover the haptic device"),
    ("wall_margin_m", 0.35, "must be at least footprint_radius_m"),
])
def test_a_footprint_the_room_rules_cannot_keep_inside_is_refused(key: str, value: float,
                                                                 needle: str) -> None:
    raw = yaml.safe_load(PARAMS_YAML.read_text())
    raw["sim"]["robot"][key] = value
    with pytest.raises(ParamsError, match=needle):
        parse_params(raw, "test.yaml")


def test_a_room_too_small_for_the_robot_is_refused() -> None:
    raw = yaml.safe_load(PARAMS_YAML.read_text())
    raw["sim"]["room_m"] = 2.5
    with pytest.raises(ParamsError, match=r"room_m 2\.5 is too small for the robot"):
        parse_params(raw, "test.yaml")
